# The catchment at the paper's scale: 1000 start poses drawn uniformly by area 3-25 m
# from the target, any heading, its own seed each; section V's scene (100 landmarks 10-30 m),
# 0.2 deg bearing noise, 20 % wrong matches, 20 Hz, aligned strategy, phi1 estimated.
# Success: issue 14's goal, done within 2 cm and 0.3 deg. About 15 min on two cores.
#   tt1d campaign paper-catchment --out runs/paper-catchment
name: paper-catchment
scale: paper
strategy: aligned
tensor: bearings
phi1: estimated
rate_hz: 20
duration_s: 250
poses:
  random: {count: 1000, radius_m: [3, 25], seed: 1}
noise_deg: [0.2]
outlier_ratio: [0.2]
landmarks: [100]
seeds: per_pose          # seed i for the i-th pose: its own world, noise and wrong matches
success: {position_m: 0.02, heading_deg: 0.3}
