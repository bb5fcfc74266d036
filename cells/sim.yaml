# The simulated cell: every device is an in-process simulator over the digital twin.
# `cell run --sim` uses this file. The layout mirrors the paper's cell (feeder beside the robot,
# close-range inspection rig, pallet and reject bin); poses are in the robot world frame, mm and deg.
schema_version: 1
name: sim
description: In-process simulated cell (digital twin) for production-lot simulation and tests
devices:
  feeder: {kind: sim}
  robot: {kind: sim}
  feeder_camera: {kind: sim}
  inspection_camera: {kind: sim}
  io: {kind: sim}
calibration:
  # ideal downward camera: 1024x768 px over the 250 x 180 mm feeding surface
  synthetic:
    px_per_mm: 3.2
    image_size: [1024, 768]
    origin_px: [112.0, 96.0]
    feeder_frame: [200.0, -520.0, 60.0, 0.0, 0.0, 0.0]
  # the inspection rig of the lab cell: a 20 mm washer spans ~590 px of the 1360x1024 close-up
  inspection_px_per_mm: 29.5
poses:
  safe: [300.0, -200.0, 260.0, 0.0, 180.0, 0.0]
  inspection: [-150.0, -450.0, 220.0, 0.0, 180.0, 0.0]
  pallet_origin: [420.0, -80.0, 40.0, 0.0, 0.0, 0.0]
  reject_drop: [450.0, 180.0, 150.0, 0.0, 180.0, 0.0]
  tool_ypr_deg: [0.0, 180.0, 0.0]
workspace:
  x_mm: [-450.0, 900.0]
  y_mm: [-900.0, 450.0]
  z_mm: [0.0, 700.0]
model:
  train_synthetic_images: 16
  seed: 11
simulation:
  hopper_parts: 400
  refill_parts: 400          # the simulated operator refills an empty hopper (long lots finish)
  defect_rate: 0.12
  seed: 1
  time_scale: 0.0
  miss_rate: 0.01
  operator: true           # a simulated operator exchanges pallets, empties the bin, answers questions
# The operator's screens and the line PLC (off unless enabled here or by `cell run --hmi/--opcua/--packtags-modbus`).
# Every server binds loopback unless `listen` names an address.
hmi:
  enabled: false
  listen: 127.0.0.1:8080
  # ideal_cycle_s: the nameplate cycle (s) for the live OEE performance; none for the simulated cell, whose
  # speed is its time_scale
# `cell serve`'s production orders: a real cell (the default, require_approved: true) takes an order only for an
# approved recipe version (cell recipe approve, the HMI's Recipes area); the simulated cell runs its recipes as
# their files are, approved or not, so that a fresh simulated cell takes orders at once.
orders:
  require_approved: false
opcua:
  enabled: false
  listen: 127.0.0.1:4840
  security_policies: [Basic256Sha256_SignAndEncrypt]
packtags_modbus:
  enabled: false
  listen: 127.0.0.1:5021
  writes_enabled: true       # the simulated cell accepts PLC commands from this machine only
  allowed_writers: [127.0.0.1]
plc_orders:
  # the line PLC's product numbers (OPC 30050 ProductID, the Modbus OrderProductID register) -> recipes
  products: {1: ka-real, 15: ka-15, 20: ka-20, 26: ka-26}
# Demo logins of the SIMULATED cell only (operator/operator, engineer/engineer, viewer/viewer); a real cell's config names its own,
# hashed with `cell hmi hash-password`.
users:
  - name: operator
    role: operator
    password_hash: scrypt:16384:8:1:d85809c4c1eb827e093d8e54b40bc519:028b4c0e506e673e2acd42b755e0f93ac897a942a249529f694bf6bae9524f54
  - name: engineer
    role: engineer
    password_hash: scrypt:16384:8:1:cfa455e188d9d8fedf8e98f007ceb111:fe1d7a553fe5486a428bcc3b8eb088f06c78ff092b03725e5b67084eecfbaad3
  - name: viewer
    role: viewer
    password_hash: scrypt:16384:8:1:a2acbbd0b130dee65ffd45502d3b2fab:4c343c8af67d2a5b52d456fabec563255908e5aef36afabfe39e8cfb38032b17
