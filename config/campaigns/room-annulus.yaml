# Issue 14's room-scale goal at 0.2 deg: every run within 1.5 cm. 200 start poses drawn
# uniformly by area 1.2-3 m from the target (room-catchment starts at 0.5 m), any heading,
# its own seed each; the embedded default's scene (60 landmarks 1.5-6 m), 20 % wrong matches,
# 10 Hz, aligned, phi1 estimated, the room preset's gains. Success: done within 1.5 cm and
# 0.3 deg (the issue's heading bound at 0.2 deg). About 30 s on one core.
#   tt1d campaign room-annulus --out runs/room-annulus --workers 1
name: room-annulus
scale: room
strategy: aligned
tensor: bearings
phi1: estimated
rate_hz: 10
duration_s: 150
poses:
  random: {count: 200, radius_m: [1.2, 3.0], seed: 1}
noise_deg: [0.2]
outlier_ratio: [0.2]
landmarks: [60]
seeds: per_pose          # seed i for the i-th pose: its own world, noise and wrong matches
success: {position_m: 0.015, heading_deg: 0.3}
