# expect: logging.level: input should be 'DEBUG', 'INFO', 'WARNING' or 'ERROR' (got 'LOUD')
# expect: logging.flush_interval: input should be less than or equal to 1 (got 5)
logging:
  level: LOUD
  flush_interval: 5
