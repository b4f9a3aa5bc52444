# expect: transport.initial_pose[2]: value is missing (too few items)
transport:
  kind: sim
  initial_pose: [1.0, -2.0]
