# CI-sized campaign at the paper's scale (tests/test_campaign_ci.py): 40 start poses drawn
# uniformly by area 3-25 m from the target, any heading, its own seed each; section V's scene
# (100 landmarks 10-30 m), 0.2 deg, 20 % wrong matches, 20 Hz, aligned, phi1 estimated.
# Success: issue 14's goal, done within 2 cm and 0.3 deg. About 2 min on one core.
#   tt1d campaign ci-paper --out runs/ci-paper --workers 2
name: ci-paper
scale: paper
strategy: aligned
tensor: bearings
phi1: estimated
poses:
  random: {count: 40, radius_m: [3, 25], seed: 14}
noise_deg: [0.2]
outlier_ratio: [0.2]
landmarks: [100]
seeds: per_pose
success: {position_m: 0.02, heading_deg: 0.3}
