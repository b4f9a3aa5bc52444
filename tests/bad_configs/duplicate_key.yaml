# expect: YAML syntax: line 5, column 1: duplicate key 'loop' (first at line 2)
loop:
  rate_hz: 30
robot: {}
loop:
  rate_hz: 50
