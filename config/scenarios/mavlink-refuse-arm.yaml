# Fault: arming FAILS (like a failed pre-arm check): clear fault, no motion, exit 1.
name: mavlink-refuse-arm
transport: mavlink
initial: [-0.55, -1.35, -35.0]
time_scale: 5.0
inject: {refuse_arm: true}
