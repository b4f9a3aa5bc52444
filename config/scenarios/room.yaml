# The embedded default of `tt1d hil` (the same values as hil_sim.scenario.Scenario()):
# a room-scale scene, about 1.5 m from the target, Pioneer-class base over CAN.
#     tt1d hil --scenario room
# Units: m, s, deg where named. Every key is optional (hil_sim/scenario.py).
name: room
transport: can                   # can | mavlink
initial: [-0.55, -1.35, -35.0]   # x m, z m, phi deg; the target is the origin, heading 0
seed: 0                          # world, sensor, encoder noise, estimator
world: {landmarks: 100, min_radius: 1.5, max_radius: 6.0, clearance: 0.3}
sensor: {noise_deg: 0.1, outlier_ratio: 0.1, dropout_ratio: 0.0}
time_scale: 1.0                  # simulated s per wall s (both processes)
bearing_rate: 30.0               # Hz (simulated)
can_interface: socketcand        # the node serves the bus on 127.0.0.1 (or socketcan: vcan0)
position_tolerance: 0.03         # m  (success: done within 3 cm ...)
heading_tolerance: 1.0           # deg (... and 1 deg)
max_wall_time: 120.0             # wall s, then the harness e-stops the run
