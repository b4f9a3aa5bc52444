# Fault: the ODrive axes stop sending heartbeats 10 s into the run (the node keeps
# running): heartbeat timeout -> fault, zero velocity then IDLE; exit 1.
name: can-heartbeats-stop
transport: can
initial: [-0.55, -1.35, -35.0]
time_scale: 5.0
inject: {stop_heartbeats_at: 10.0}
