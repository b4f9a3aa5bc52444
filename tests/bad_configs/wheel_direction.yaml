# expect: robot.left_wheel_direction: input should be 1 or -1 (got 2)
robot:
  left_wheel_direction: 2
