# tt1d embedded default: the in-process simulator (transport kind "sim"), room scale
# (start about 1.5 m from the target, like a Pioneer-class indoor run).
# `tt1d run` without --config loads this file; `tt1d check-config FILE --print` shows
# every key with its default. Units: m, s, rad/s, deg where named.

robot:
  wheel_radius: 0.0825        # m
  wheel_separation: 0.38      # m (track width)
  gear_ratio: 1.0             # motor rev per wheel rev
  left_wheel_direction: 1
  right_wheel_direction: 1
  max_wheel_speed: null       # motor rev/s (null: unlimited)
  linear:
    x: {max_velocity: 0.5, max_acceleration: 1.0}     # m/s, m/s^2
  angular:
    z: {max_velocity: 1.5, max_acceleration: 3.0}     # rad/s, rad/s^2

controller:
  strategy: aligned
  tau: 12.0                   # s, duration of the position step (paper: 100 s at 10-20 m)
  metric_normaliser: 1.5      # m, about the start distance
  bootstrap_speed: 0.05       # m/s
  bootstrap_max_duration: 40.0

estimation:
  method: calibrated
  threshold_deg: 2.0
  min_inliers: 8

loop:
  rate_hz: 30.0
  max_frame_age: 0.5          # s
  min_triplets: 8
  spin_s: 0.002               # s busy-wait before each deadline (jitter vs CPU)
  time_scale: 1.0             # sim only: >1 runs faster than real time

supervisor:
  min_inliers: 8
  estimate_timeout: 1.0       # s
  feedback_timeout: 0.5       # s
  arm_timeout: 10.0           # s
  max_run_time: 300.0         # s
  max_hold_time: 30.0         # s
  hold_recovery_time: 0.5     # s
  estop_file: null

transport:
  kind: sim
  initial_pose: [-0.55, -1.35, -35.0]    # x m, z m, phi deg
  seed: 0
  world: {landmarks: 100, min_radius: 1.5, max_radius: 6.0, clearance: 0.3}
  sensor: {noise_deg: 0.1, outlier_ratio: 0.1, dropout_ratio: 0.0}
  frame_rate_hz: 30.0
  frame_latency: 0.0
  tensor: bearings

target:
  view_file: null             # sim: measured at the origin

logging:
  root_dir: runs
  record: true
  level: INFO
  flush_interval: 1.0         # s
  lock_file: /tmp/tt1d.lock
  on_write_error: stop        # record not writable (disk full): stop | continue
