# Four room-scale initial poses 1.3-2.2 m from the target (the embedded default's and
# three others) x 10 seeds at 0.2 and 0.5 deg of bearing noise, 20 % wrong matches,
# 60 landmarks 1.5-6 m, 10 Hz, the room-scale gains (the sweep of bench/homing_noise.py
# --scale room; goal: every run within 3 cm and 1 deg). About 1 min on two cores.
#   tt1d campaign room-poses --out runs/room-poses
name: room-poses
scale: room
strategy: aligned
tensor: bearings
phi1: estimated
rate_hz: 10
duration_s: 150
poses:
  list:                   # x m, z m, phi deg
    - [-0.55, -1.35, -35.0]
    - [0.8, -1.1, 25.0]
    - [-1.2, -0.6, 80.0]
    - [0.4, -2.1, -15.0]
noise_deg: [0.2, 0.5]
outlier_ratio: [0.2]
landmarks: [60]
seeds: 10
success: {position_m: 0.03, heading_deg: 1.0}
