# Issue 14's harder conditions at the paper's scale: 40 % wrong matches, 30 landmarks,
# 10 Hz (goal: every run done within 5 cm; the distribution is the summary's line). 200
# start poses drawn uniformly by area 3-25 m from the target, any heading, its own seed each;
# section V's scene (landmarks 10-30 m), 0.2 deg bearing noise, aligned, phi1 estimated.
# Success: done within 5 cm and 1 deg (no heading bound named; the preset's).
# About 1 min on one core.
#   tt1d campaign paper-hard --out runs/paper-hard --workers 1
name: paper-hard
scale: paper
strategy: aligned
tensor: bearings
phi1: estimated
rate_hz: 10
duration_s: 250
poses:
  random: {count: 200, radius_m: [3, 25], seed: 1}
noise_deg: [0.2]
outlier_ratio: [0.4]
landmarks: [30]
seeds: per_pose          # seed i for the i-th pose: its own world, noise and wrong matches
success: {position_m: 0.05, heading_deg: 1.0}
