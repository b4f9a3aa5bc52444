# tt1d controller side of `tt1d hil --transport can` (the HIL simulator: two simulated
# ODrive axes, `python -m hil_sim.can_node`, serving socketcand on 127.0.0.1).
# `tt1d hil` fills in at start-up: transport.can.port (the node's ephemeral port; or the
# kernel channel), transport.bearing_udp.port, transport.seed, loop.time_scale and
# target.view_file (the view the simulator measures at the origin: the teach step).
# Room scale (start about 1.5 m from the target, Pioneer-class base): the room preset.

preset: room          # gains, limits, loop rate of presets/room.yaml; keys below win

robot:
  wheel_radius: 0.0825        # m
  wheel_separation: 0.38      # m (track width)
  gear_ratio: 1.0             # motor rev per wheel rev
  left_wheel_direction: -1    # mirrored mounting (the node uses the same robot section)
  right_wheel_direction: 1
  max_wheel_speed: 5.0        # motor rev/s

controller:
  strategy: aligned
  phi1_mode: estimated        # the true initial heading stays in the simulator

estimation:
  method: calibrated
  threshold_deg: 2.0
  min_inliers: 8

loop:
  max_frame_age: 0.5          # s
  min_triplets: 8
  spin_s: 0.0                 # s: no busy-wait (the simulator shares the cores)

supervisor:
  min_inliers: 8
  estimate_timeout: 1.0       # s
  feedback_timeout: 0.5       # s
  arm_timeout: 10.0           # s
  max_run_time: 120.0         # s (simulated)
  max_hold_time: 10.0         # s
  hold_recovery_time: 0.5     # s

transport:
  kind: can
  hil: true
  can:
    interface: socketcand
    channel: vcan0
    host: 127.0.0.1
    port: 29536               # replaced by the node's port
    firmware: "0.6"           # ODrive Pro/S1/Micro CANSimple; "0.5": ODrive v3.x
    left_node_id: 0
    right_node_id: 1
    input_mode: vel_ramp
    heartbeat_timeout: 0.4    # s: 4 heartbeats at the firmware's default 100 ms
  bearing_udp:
    host: 127.0.0.1
    port: 0                   # replaced by a free port

logging:
  root_dir: runs
  record: true
  level: INFO
  flush_interval: 1.0
