# Largest size of the KArtridge family (OD 26.5 mm, widest teeth 2.11 mm). Tooth layout (21 teeth +
# 3 notches at 60/180/300 deg on a 15 deg grid) and proportions are assumed.
schema_version: 1
name: ka-26
description: Largest KArtridge size (OD 26.5 mm), 21 teeth and 3 notches on a 15 deg grid.
geometry:
  od_mm: 26.5
  id_mm: 19.0
  root_d_mm: 23.0
  thickness_mm: 0.6
  tooth_count: 21
  pitch_deg: 15.0
  notch_positions_deg: [60, 180, 300]
  tooth_width_mm: 2.11
  tooth_width_tol_mm: 0.25
  tooth_length_mm: 1.75
  tooth_length_tol_mm: 0.25
  pitch_tol_deg: 1.5
  bend_deg: 20.0
vision:
  feeder:
    size_tol_frac: 0.2
    max_aspect_dev: 0.2
    fill_min: 0.2
    fill_max: 0.9
    clearance_mm: 3.0
    polar: {n_angles: 50, n_pixels: 25, l_ignored_frac: 0.0}   # ~1250 features, as in the author's notebook
  orientation:
    min_confidence: 0.8
  inspection:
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
  pitch_x_mm: 32.0
  pitch_y_mm: 32.0
  reject_capacity: 200
