# CI-sized campaign at room scale (about a minute on two cores): the 4 room poses of
# the embedded default's scene x 2 seeds, estimated tensor, 0.2 deg, 20 % wrong matches.
#   tt1d campaign ci-room --out runs/ci-room --workers 2
name: ci-room
scale: room               # 60 landmarks 1.5-6 m, 30 Hz, 150 s, success 3 cm and 1 deg
strategy: aligned
tensor: bearings
phi1: estimated
poses:
  list:                   # x m, z m, phi deg
    - [-0.55, -1.35, -35.0]
    - [0.8, -1.1, 25.0]
    - [-1.2, -0.6, 80.0]
    - [0.4, -2.1, -15.0]
noise_deg: [0.2]
outlier_ratio: [0.2]
landmarks: [60]
seeds: 2                  # 0 and 1
