# Issue 14's paper-scale goal at 0.5 deg bearing noise: every run within 4 cm. 200 start
# poses drawn uniformly by area 3-25 m from the target, any heading, its own seed each;
# section V's scene (100 landmarks 10-30 m), 20 % wrong matches, 20 Hz, aligned strategy,
# phi1 estimated. Success: done within 4 cm and 1 deg (the issue names no heading bound at
# 0.5 deg; the preset's). About 5 min on one core.
#   tt1d campaign paper-catchment-noise05 --out runs/paper-catchment-noise05 --workers 1
name: paper-catchment-noise05
scale: paper
strategy: aligned
tensor: bearings
phi1: estimated
rate_hz: 20
duration_s: 250
poses:
  random: {count: 200, radius_m: [3, 25], seed: 1}
noise_deg: [0.5]
outlier_ratio: [0.2]
landmarks: [100]
seeds: per_pose          # seed i for the i-th pose: its own world, noise and wrong matches
success: {position_m: 0.04, heading_deg: 1.0}
