# expect: transport.initial_pose: initial_pose coincides with the target (the origin)
transport:
  kind: sim
  initial_pose: [0.0, 0.0, 10.0]
