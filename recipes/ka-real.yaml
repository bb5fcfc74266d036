# The real washer of the laboratory cell, as seen in ../shared/data/real/closeup/VisionDemo_sw_closeup.png.
#
# Measured on that close-up (Otsu silhouette, polar profile around the blob centroid; radii in px):
#   hole radius ~207, ring radius at the tooth roots ~257, tooth tips ~296 (tip/ring ~1.16, cf. 296/255);
#   15 teeth on a 20 deg grid (18 positions) with 3 toothless notches at ~60/180/300 deg (image axes);
#   a tooth spans ~11 deg at mid-length (r ~275 px).
# Assumed (the image has no absolute scale): od_mm = 20.0, mid-family (KArtridge 15..26.5 mm).
# Derived from the ratios with that OD: root_d = 20 * 257/296 = 17.4, id = 20 * 207/296 = 14.0,
#   tooth length = (20 - 17.4)/2 = 1.3, tooth width = 11 deg at r = 9.3 mm = 1.8 mm (family 1.4..2.11).
# Assumed, not measured: thickness, bend, tolerances.
schema_version: 1
name: ka-real
description: Real lab washer (15 teeth, 3 notches); OD assumed 20 mm, other sizes from the close-up ratios.
geometry:
  od_mm: 20.0
  id_mm: 14.0
  root_d_mm: 17.4
  thickness_mm: 0.5        # assumed
  tooth_count: 15
  pitch_deg: 20.0
  notch_positions_deg: [60, 180, 300]
  tooth_width_mm: 1.8
  tooth_width_tol_mm: 0.3
  tooth_length_mm: 1.3
  tooth_length_tol_mm: 0.25
  pitch_tol_deg: 2.0
  bend_deg: 20.0           # assumed; the side view shows the teeth bent to one side
vision:
  feeder:
    # No fixed window: derived from od_mm and the feeder calibration (the two real feeder images were
    # taken at different scales: 43-45 px and 60 px boxes).
    size_tol_frac: 0.2
    max_aspect_dev: 0.2
    fill_min: 0.2
    fill_max: 0.9
    clearance_mm: 3.0
    polar: {n_angles: 50, n_pixels: 25, l_ignored_frac: 0.0}   # ~1250 features, as in the author's notebook
  orientation:
    min_confidence: 0.8
  inspection:
    size_px: [500, 650]    # the close-up box is 582 x 589 px
    polar: {n_angles: 360, n_pixels: 60, l_ignored_frac: 0.667}   # l_ignored = r / 1.5 as in the paper
feeder:
  dispense: {reps: 3, speed: 5}
  flip: {reps: 2, speed: 6}
  feed-forward: {reps: 2, speed: 5}
  feed-backward: {reps: 2, speed: 5}
  flip-forward: {reps: 2, speed: 6}
  flip-backward: {reps: 2, speed: 6}
  purge: {reps: 64, speed: 5}
  # First matching row wins; the last row is the default.
  strategy:
    - {when: {pickable_correct: ">=1"}, then: pick}
    - {when: {total: 0, empty_dispenses: ">=1"}, then: dispense, reps: 6}   # hopper running low: dispense longer
    - {when: {total: 0}, then: dispense}
    - {when: {total: "<=3", flips_since_dispense: ">=4"}, then: dispense}  # a few that flips do not free: bring more
    - {when: {total: ">40"}, then: purge, reps: 5}                          # too many to separate (piles count with their size)
    - {when: {piled: ">=12"}, then: purge, reps: 3}                         # a big pile: move it back, the rear ones out
    - {when: {clusters: ">=1"}, then: flip}                                 # touching groups, small piles: toss them apart
    - {when: {correct: ">=1", total: ">20"}, then: feed-backward}           # crowded: spread back
    - {when: {correct: ">=1"}, then: feed-forward}                          # right side up but touching / at the border
    - {when: {incorrect: ">=1"}, then: flip}
    - {when: {unknown: ">=1"}, then: flip}
    - {when: {}, then: flip}
  max_flips_without_pick: 10
  max_failed_picks: 3
  max_vision_retries: 2
  max_empty_dispenses: 3
robot:
  speed_pct: 30
  approach_dz_mm: 5.0      # the author's script approached 5 mm above the washer
  pick_dz_mm: 0.5
  grip_with: open          # the gripper opens inside the hole
  settle_s: 0.2
pallet:
  rows: 5
  cols: 8
  pitch_x_mm: 25.0
  pitch_y_mm: 25.0
  reject_capacity: 200
