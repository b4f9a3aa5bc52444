# expect: loop.rate_hz: input should be a valid number, unable to parse string as a number (got 'fast')
loop:
  rate_hz: fast
