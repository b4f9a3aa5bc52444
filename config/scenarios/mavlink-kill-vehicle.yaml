# Fault: the vehicle process is SIGKILLed 12 s into the run: link loss (no messages
# for supervisor.feedback_timeout / no heartbeat for mavlink.link_timeout) -> fault, exit 1.
name: mavlink-kill-vehicle
transport: mavlink
initial: [-0.55, -1.35, -35.0]
time_scale: 5.0
inject: {kill_simulator_at: 12.0}
