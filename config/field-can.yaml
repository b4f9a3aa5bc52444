# tt1d field run: two ODrive axes (CANSimple) on the robot's CAN bus, bearing frames from
# a vision process over loopback UDP. Copy, adapt, then:
#     tt1d check-config field-can.yaml && tt1d run --config field-can.yaml
# Every key not given here keeps its default (`tt1d check-config FILE --print`).

preset: room          # gains, limits, loop rate of presets/room.yaml; keys below win

robot:
  wheel_radius: 0.0825          # m (Pioneer 3-AT class wheel)
  wheel_separation: 0.38        # m, track width
  gear_ratio: 1.0               # motor rev per wheel rev (direct drive hub motors: 1)
  left_wheel_direction: -1      # mirrored mounting: positive motor speed drives backwards
  right_wheel_direction: 1
  max_wheel_speed: 5.0          # motor rev/s, hard cap applied by the supervisor
  linear:
    x: {max_velocity: 0.3, max_acceleration: 0.5}    # m/s, m/s^2
  angular:
    z: {max_velocity: 0.8, max_acceleration: 1.5}    # rad/s, rad/s^2

controller:
  strategy: aligned
  tau: 15.0                     # s; scale with the start distance (paper: 100 s at 10-20 m)
  phi1_mode: estimated          # the true initial heading is unknown on a real robot

estimation:
  threshold_deg: 2.0
  min_inliers: 8

loop:
  max_frame_age: 0.3            # s: frames older than this -> hold
  realtime_priority: 50         # SCHED_FIFO (needs CAP_SYS_NICE; see tt1d.service)

supervisor:
  min_inliers: 10
  estimate_timeout: 0.5         # s
  feedback_timeout: 0.3         # s without heartbeats/encoder estimates -> fault
  arm_timeout: 5.0              # s
  max_run_time: 120.0           # s
  max_hold_time: 10.0           # s
  estop_file: /run/tt1d/estop   # touch this file to e-stop (e.g. from a remote switch)

transport:
  kind: can
  can:
    interface: socketcan        # kernel SocketCAN
    channel: can0               # ip link set can0 up type can bitrate 250000
    firmware: "0.6"             # the axes' ODrive firmware: "0.6" (Pro, S1, Micro) or "0.5" (v3.x)
    left_node_id: 0
    right_node_id: 1
    input_mode: vel_ramp
    heartbeat_timeout: 0.4      # s: 4 heartbeats at the firmware's default 100 ms
  bearing_udp:
    host: 127.0.0.1             # the vision process sends here (drivers/bearing_udp.py)
    port: 29537
    # sender: 127.0.0.1:40000   # accept this sender only (default: the first, re-pinned
    #                           # after sender_timeout s of silence)
    sender_timeout: 1.0         # s
    max_rejected: 10            # hold while this many frames were dropped (foreign,
    reject_window: 1.0          #   out of order, bad) in the last reject_window s
    # auth_key_file: /etc/tt1d/bearing.key   # HMAC-SHA256 key (hex or raw): tags required

target:
  view_file: target.npz         # taught with `tt1d teach`; relative to this file

logging:
  root_dir: /var/lib/tt1d/runs
  level: INFO
  flush_interval: 1.0
  lock_file: /run/tt1d/tt1d.lock
  on_write_error: stop        # record not writable (disk full): stop | continue
