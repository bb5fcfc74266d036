# The laboratory cell of the star-washer paper as a cell config: an anyfeed SX240 on RS-232, an Adept Viper
# s850 on a SmartController CX running adapters/vplus/cellserver.V2, two Allied Vision Prosilica GigE cameras
# (GC1020 above the feeder, GC1350 at the inspection rig) and a Modbus TCP remote I/O coupler.
#
# Copy this file to cells/<your-cell>.yaml and replace every value marked REPLACE before the first run.
# Poses and workspace below are the layout of cells/sim.yaml (a starting point, not your cell): teach them
# on the robot and write the values read with `cell device robot --host ... pose`.
#
# Relative paths (calibration.file, model.file) are relative to this file's folder: calib/feeder.yaml means
# cells/calib/feeder.yaml. A missing file is reported by `cell run`, not by validation.
#
#   cell vision calibrate intrinsics --images board/*.png --board 7x5 --square-mm 30 -o cells/calib/intrinsics.yaml
#   cell vision calibrate plane --image feeder-board.png --intrinsics cells/calib/intrinsics.yaml \
#       --board 19x9 --square-mm 10 --feeder-frame=10.546,-695.157,64.996,-73.294,179.571,-73.027 \
#       -o cells/calib/feeder.yaml
#   cell vision train --labels labels.csv --recipe ka-real --px-per-mm <px/mm of the calibration> \
#       --out cells/models/ka-real.model
#   cell run --config cells/lab-example.yaml --recipe ka-real --parts 20
schema_version: 1
name: lab-example
description: Laboratory cell of the paper (anyfeed SX240, Viper s850, GC1020 + GC1350, Modbus I/O); replace the placeholders
devices:
  # RS-232 through a USB adapter, 9600 8N1 (a serial device server works too: socket://HOST:PORT)
  feeder: {kind: anyfeed, port: /dev/ttyUSB0}
  robot:
    kind: vplus
    host: 192.0.2.10       # REPLACE: the SmartController's IP (192.0.2.x is a documentation address)
    port: 1234             # cs.port in cellserver.V2's cs_config
    legacy: false          # true for the original AdeptServer `server` program (no error/state replies)
  feeder_camera:
    kind: gige
    # REPLACE: the device id or serial that `cell device camera list` prints for the GC1020 (an IP also
    # works and opens without the ~1 s discovery)
    id: Allied Vision Technologies-GC1020-REPLACE
    exposure_us: 5000
    gain: 0
    timeout_s: 2.0
  inspection_camera:
    kind: gige
    id: Allied Vision Technologies-GC1350M-REPLACE   # REPLACE: the GC1350M's id, serial or IP
    exposure_us: 8000
    gain: 0
    timeout_s: 2.0
  io:
    kind: modbus
    host: 192.0.2.20       # REPLACE: the coupler's IP
    port: 502
    device_id: 1           # Modbus unit id (some gateways want 255 or 0)
    map:
      # Modbus protocol addresses from 0 (a manual's 00001 / 10001 is address 0). active_low: the wire level
      # is the inverse of the signal (a normally closed contact read as "pressed = 1", an inverting driver).
      gripper_on_io: false  # the gripper valves hang on the robot controller (SIGNAL 99/100 in cellserver.V2)
      outputs: {gripper_open: 0, gripper_close: 1, light_green: 2, light_amber: 3, light_red: 4, buzzer: 5}
      inputs:
        part_present: {address: 0}                 # sensor at the gripper: 1 = a washer is held
        door_closed: {address: 1}                  # guard door switch: 1 = closed
        estop_ok: {address: 2, active_low: false}  # safety relay feedback: 1 = E-stop chain healthy
calibration:
  # Intrinsics + feeder plane + feeder frame, made with `cell vision calibrate intrinsics` and `... plane`
  # (see the commands above). The paper's feeder frame in robot coordinates was
  # [10.546, -695.157, 64.996, -73.294, 179.571, -73.027] (x, y, z mm, yaw, pitch, roll deg, ZYZ').
  file: calib/feeder.yaml
  # Scale of the close-up at the inspection rig: the 20 mm washer spans ~590 px of the GC1350's 1360x1024.
  # Measure it on your rig (a part of known OD in `cell vision inspect --px-per-mm ...`).
  inspection_px_per_mm: 29.5
poses:
  # Robot world frame: x, y, z mm and yaw, pitch, roll deg (V+ ZYZ'). REPLACE all with taught values.
  safe: [300.0, -200.0, 260.0, 0.0, 180.0, 0.0]            # clear of the feeder camera's field of view
  inspection: [-150.0, -450.0, 220.0, 0.0, 180.0, 0.0]     # held washer in front of the GC1350
  pallet_origin: [420.0, -80.0, 40.0, 0.0, 0.0, 0.0]       # slot row 0, col 0 (+x columns, +y rows)
  reject_drop: [450.0, 180.0, 150.0, 0.0, 180.0, 0.0]      # above the reject bin
  tool_ypr_deg: [0.0, 180.0, 0.0]                          # tool orientation when picking (gripper down)
workspace:
  # Every target must lie in this box (checked before anything is sent to the robot). The Viper s850 reaches
  # ~855 mm; narrow the box to the cell's fences.
  x_mm: [-450.0, 860.0]
  y_mm: [-860.0, 450.0]
  z_mm: [0.0, 700.0]
model:
  # The orientation classifier for this cell's feeder camera and the recipe it runs (the file records the
  # recipe's vision digest; a model trained for other vision settings or features is refused at start-up).
  # sha256 pins the file: `cell vision train` prints it (or `sha256sum cells/models/ka-real.model`); the cell
  # refuses a model file without a pin or with another digest.
  file: models/ka-real.model
  # sha256: REPLACE with the digest printed by cell vision train
simulation:
  # No simulated operator on a real cell (the default): the operator exchanges pallets and answers the
  # cell's questions at the console.
  operator: false
interlocks:
  poll_period_ms: 50       # guard door, E-stop chain and the robot's E-stop/power state
  # rows: replace the default table as a whole (cell packml table --config FILE prints it), e.g.
  # - {name: door, input: io.door_closed, reaction: hold, alarm: DOOR_OPEN, remedy: "close the door, then Unhold"}
images:
  # Production images: every reject close-up and every 50th feeder frame with what vision saw drawn over it,
  # in a ring of at most 2 GB (the oldest go first); referenced from the trace (table images).
  # served by systemd (deploy/washer-cell@.service) this file is /etc/washer-cell/<cell>.yaml, read-only to the
  # service: there name a folder it may write, /var/lib/washer-cell/images
  dir: images              # relative to this file's folder: cells/images
  max_mb: 2000
  feeder_every_n: 50
