# An example fault plan for the simulated cell: `cell run --sim --faults cells/faults/example.yaml`,
# `cell sim lot --faults ...` or `cell sim serve --faults ...`. `cell faults kinds` lists every device and kind.
# Each fault has one trigger: at_step (+ part), on_command (+ nth), after_s, or probability (+ seed).
# Unattended (no terminal), the run ends Aborted at the robot's timeout, exit 1, with everything traced; at a
# terminal the operator answers with clear, reset, start and the lot goes on. `cell faults matrix` runs every
# device x kind x step with that recovery.
name: example
faults:
  # the feeder's second motor overloads during the flip of the third washer (latched until the reset x=30)
  - {device: feeder, kind: servo_error, trigger: {at_step: flip, part: 3}, params: {motor: 2}}
  # the robot's reply to one motion is lost: the cell times out, asks where the washer is, and goes on
  - {device: robot, kind: timeout, trigger: {at_step: palletize, part: 5}}
  # one feeder frame with missing stream packets
  - {device: feeder_camera, kind: lost_packets, trigger: {at_step: identify, part: 7}}
  # the guard door is opened for half a second after 4 s of the lot
  - {device: io, kind: door_open, trigger: {after_s: 4.0}, params: {duration_s: 0.5}}
