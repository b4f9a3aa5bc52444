# The catchment at room scale: 500 start poses drawn uniformly by area 0.5-3 m from the
# target, any heading, one seed each; the embedded default's scene (60 landmarks 1.5-6 m),
# 0.2 deg bearing noise, 20 % wrong matches, 10 Hz, aligned strategy, phi1 estimated, the
# room-scale gains (tau 12 s, metric_normaliser 1.5 m, bootstrap 0.05 m/s).
# Success: done within 3 cm and 1 deg. About 1 min on two cores.
#   tt1d campaign room-catchment --out runs/room-catchment
name: room-catchment
scale: room
strategy: aligned
tensor: bearings
phi1: estimated
rate_hz: 10
duration_s: 150
poses:
  random: {count: 500, radius_m: [0.5, 3.0], seed: 1}
noise_deg: [0.2]
outlier_ratio: [0.2]
landmarks: [60]
seeds: [0]
success: {position_m: 0.03, heading_deg: 1.0}
