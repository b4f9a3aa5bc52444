# tt1d embedded default: the in-process simulator (transport kind "sim"), room scale
# (start about 1.5 m from the target, like a Pioneer-class indoor run). The room preset
# (presets/room.yaml: gains, limits, loop rate, scene) is its base; keys here add to it.
# `tt1d run` without --config loads this file; `tt1d check-config FILE --print` shows
# every key with its default. Units: m, s, rad/s, deg where named.

preset: room                  # limits, controller gains, loop rate, scene

robot:
  wheel_radius: 0.0825        # m
  wheel_separation: 0.38      # m (track width)
  gear_ratio: 1.0             # motor rev per wheel rev
  left_wheel_direction: 1
  right_wheel_direction: 1
  max_wheel_speed: null       # motor rev/s (null: unlimited)

estimation:
  method: calibrated
  threshold_deg: 2.0
  min_inliers: 8

loop:
  max_frame_age: 0.5          # s
  min_triplets: 8
  spin_s: 0.002               # s busy-wait before each deadline (jitter vs CPU)
  time_scale: 1.0             # sim only: >1 runs faster than real time

supervisor:
  min_inliers: 8
  estimate_timeout: 1.0       # s
  feedback_timeout: 0.5       # s
  arm_timeout: 10.0           # s
  max_hold_time: 30.0         # s
  hold_recovery_time: 0.5     # s
  estop_file: null

transport:
  kind: sim                   # the preset's start pose, scene, sensor and frame rate
  seed: 0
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
