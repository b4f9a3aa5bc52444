# expect: robot.linear.x.max_acceleration: input should be greater than 0 (got 0)
robot:
  linear:
    x:
      max_velocity: 0.5
      max_acceleration: 0
