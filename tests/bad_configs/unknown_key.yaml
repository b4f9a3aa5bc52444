# expect: robot.wheel_radiu: unknown key; did you mean 'wheel_radius'?
robot:
  wheel_radiu: 0.1
