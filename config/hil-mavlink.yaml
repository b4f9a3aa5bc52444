# tt1d controller side of `tt1d hil --transport mavlink` (the HIL vehicle: a simulated
# ArduPilot Rover, `python -m hil_sim.mavlink_vehicle`, on loopback UDP).
# `tt1d hil` fills in at start-up: transport.mavlink.connection (udpin on a free port;
# the vehicle sends there with udpout), transport.bearing_udp.port, transport.seed,
# loop.time_scale and target.view_file (the view the vehicle measures at the origin).
# Room scale (start about 1.5 m from the target): the room preset.

preset: room          # gains, limits, loop rate of presets/room.yaml; keys below win

robot:
  # ArduPilot does the wheel mixing; the geometry only feeds max_wheel_speed (unused)
  wheel_radius: 0.0825
  wheel_separation: 0.38

controller:
  strategy: aligned
  phi1_mode: estimated

estimation:
  method: calibrated
  threshold_deg: 2.0
  min_inliers: 8

loop:
  max_frame_age: 0.5
  min_triplets: 8
  spin_s: 0.0

supervisor:
  min_inliers: 8
  estimate_timeout: 1.0
  feedback_timeout: 1.0       # s: ATTITUDE / LOCAL_POSITION_NED at transport.mavlink.stream_rate
  arm_timeout: 10.0           # s: heartbeat (1 Hz), GUIDED and arming with acks
  max_run_time: 120.0
  max_hold_time: 10.0
  hold_recovery_time: 0.5

transport:
  kind: mavlink
  hil: true
  mavlink:
    connection: udpin:127.0.0.1:14550   # replaced by a free port
    heartbeat_timeout: 5.0
    link_timeout: 3.0
    ack_timeout: 1.0
    command_retries: 3
    stream_rate: 10.0           # Hz asked for ATTITUDE, LOCAL_POSITION_NED (vehicle default 1 Hz)
    stream_timeout: 3.0         # s: they must arrive (and keep arriving) within this
  bearing_udp:
    host: 127.0.0.1
    port: 0

logging:
  root_dir: runs
  record: true
  level: INFO
  flush_interval: 1.0
