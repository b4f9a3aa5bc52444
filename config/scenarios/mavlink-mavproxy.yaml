# The room-scale homing through a real ground-station stack: the simulated ArduPilot Rover
# talks to MAVProxy (--master udpin), MAVProxy forwards to the controller (--out udpout).
# Needs MAVProxy (.ci/run installs it with --no-deps).
#     tt1d hil --scenario mavlink-mavproxy
name: mavlink-mavproxy
transport: mavlink
mavproxy: true
initial: [0.8, -1.25, 20.0]
sensor: {noise_deg: 0.1, outlier_ratio: 0.15}
seed: 3
time_scale: 5.0
