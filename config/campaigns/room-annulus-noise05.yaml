# Issue 14's room-scale goal at 0.5 deg: every run within 3 cm. room-annulus's 200 start
# poses (1.2-3 m from the target, any heading, its own seed each), 0.5 deg bearing noise,
# 20 % wrong matches, 60 landmarks 1.5-6 m, 10 Hz, aligned, phi1 estimated. Success: done
# within 3 cm and 1 deg (no heading bound named at 0.5 deg; the preset's). About 1 min.
#   tt1d campaign room-annulus-noise05 --out runs/room-annulus-noise05 --workers 1
name: room-annulus-noise05
scale: room
strategy: aligned
tensor: bearings
phi1: estimated
rate_hz: 10
duration_s: 150
poses:
  random: {count: 200, radius_m: [1.2, 3.0], seed: 1}
noise_deg: [0.5]
outlier_ratio: [0.2]
landmarks: [60]
seeds: per_pose          # seed i for the i-th pose: its own world, noise and wrong matches
success: {position_m: 0.03, heading_deg: 1.0}
