# Scale preset "room": the later real-robot experiment (a Pioneer-class base starting
# about 1.5 m from the target). The room gains (tau 12 s, metric normaliser 1.5 m, a
# 0.05 m/s bootstrap for at most 40 s, orientation gain k_w 1), the robot's limits, its
# scene (landmarks 1.5-6 m from the target) and a 30 Hz loop. The embedded default, the
# HIL and field configurations, room campaigns (`scale: room`) and the simulators start
# from this; a file's own keys win.
robot:
  linear:
    x: {max_velocity: 0.5, max_acceleration: 1.0}     # m/s, m/s^2
  angular:
    z: {max_velocity: 1.5, max_acceleration: 3.0}     # rad/s, rad/s^2
controller:
  strategy: aligned
  tau: 12.0                   # s, duration of the position step
  metric_normaliser: 1.5      # m, about the start distance
  bootstrap_speed: 0.05       # m/s
  bootstrap_max_duration: 40.0  # s
  k_w: 1.0                    # orientation gain, 1/s
loop:
  rate_hz: 30.0
supervisor:
  max_run_time: 300.0         # s
transport:
  kind: sim
  initial_pose: [-0.55, -1.35, -35.0]    # x m, z m, phi deg
  world: {landmarks: 100, min_radius: 1.5, max_radius: 6.0, clearance: 0.3}
  sensor: {noise_deg: 0.1, outlier_ratio: 0.1, dropout_ratio: 0.0}
  frame_rate_hz: 30.0
