# tt1d field run: an ArduPilot Rover (GUIDED mode) over MAVLink, bearing frames from a
# vision process over loopback UDP. Copy, adapt, then:
#     tt1d check-config field-mavlink.yaml && tt1d run --config field-mavlink.yaml
# Every key not given here keeps its default (`tt1d check-config FILE --print`).

preset: room          # gains, limits, loop rate of presets/room.yaml; keys below win

robot:
  # ArduPilot does the wheel mixing; geometry here only feeds max_wheel_speed (unused)
  wheel_radius: 0.06
  wheel_separation: 0.30
  linear:
    x: {max_velocity: 0.4, max_acceleration: 0.6}    # m/s, m/s^2
  angular:
    z: {max_velocity: 1.0, max_acceleration: 2.0}    # rad/s, rad/s^2

controller:
  strategy: aligned
  tau: 15.0
  phi1_mode: estimated

loop:
  max_frame_age: 0.3

supervisor:
  feedback_timeout: 1.5         # s: MAVLink telemetry is slower than CAN
  arm_timeout: 15.0             # s: heartbeat, GUIDED, arming with acks
  max_run_time: 120.0
  max_hold_time: 10.0

transport:
  kind: mavlink
  mavlink:
    connection: /dev/ttyACM0    # or udpin:0.0.0.0:14550 behind MAVProxy
    baud: 115200
    target_system: 1
    heartbeat_timeout: 10.0
    link_timeout: 3.0
    # the driver asks for ATTITUDE and LOCAL_POSITION_NED at this rate
    # (SET_MESSAGE_INTERVAL; REQUEST_DATA_STREAM on firmware without it); SRn_* alone
    # give 1 Hz on Rover. No stream within stream_timeout: fault.
    stream_rate: 10.0
    stream_timeout: 3.0
  bearing_udp:
    host: 127.0.0.1
    port: 29537

target:
  view_file: target.npz         # taught with `tt1d teach`; relative to this file

logging:
  root_dir: /var/lib/tt1d/runs
  level: INFO
  lock_file: /run/tt1d/tt1d.lock
  on_write_error: stop        # record not writable (disk full): stop | continue
