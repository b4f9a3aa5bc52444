# Scale preset "paper": section V of the reference paper. An ideal unicycle limited only
# by the controller's own saturation (no acceleration limit), the paper's gains (the
# ControllerConfig defaults: tau 100 s, metric normaliser 10 m), its scene (landmarks
# 10-30 m from the target), starts 10-25 m out, 20 Hz. A configuration file, a campaign
# (`scale: paper`) or `tt1d simulate --scale paper` starts from this; its own keys win.
robot:
  linear:
    x: {max_velocity: 1.0, max_acceleration: null}      # m/s, m/s^2 (controller's limit)
  angular:
    z: {max_velocity: 1.5, max_acceleration: null}      # rad/s, rad/s^2
controller:
  strategy: aligned
loop:
  rate_hz: 20.0
supervisor:
  max_run_time: 600.0         # s
transport:
  kind: sim
  initial_pose: [-4.0, -14.0, -24.0]    # x m, z m, phi deg (Table I, pose 2)
  world: {landmarks: 100, min_radius: 10.0, max_radius: 30.0, clearance: 1.0}
  sensor: {noise_deg: 0.2, outlier_ratio: 0.2, dropout_ratio: 0.0}
  frame_rate_hz: 20.0
