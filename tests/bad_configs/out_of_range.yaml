# expect: robot.wheel_radius: input should be greater than 0 (got -0.1)
robot:
  wheel_radius: -0.1
