# expect: transport.initial_pose: the start position coincides with the target (the origin)
transport:
  kind: sim
  initial_pose: [0.0, 0.0, 10.0]
