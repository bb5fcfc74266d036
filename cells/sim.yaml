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
