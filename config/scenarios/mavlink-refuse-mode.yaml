# Fault: the vehicle DENIES GUIDED: clear fault (arming timeout naming the refusal),
# no motion, exit 1.
name: mavlink-refuse-mode
transport: mavlink
initial: [-0.55, -1.35, -35.0]
time_scale: 5.0
inject: {refuse_mode: true}
