# expect: YAML syntax: line 4, column 5: expected
robot:
  wheel_radius: [0.1
loop: {}
