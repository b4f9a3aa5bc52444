# Fault: the CAN simulator (and with it the socketcand bus) is SIGKILLed 10 s into the
# run (simulated time): the controller must zero, fault (bus lost / heartbeat timeout)
# and exit 1.
name: can-kill-simulator
transport: can
initial: [-0.55, -1.35, -35.0]
time_scale: 5.0
inject: {kill_simulator_at: 10.0}
