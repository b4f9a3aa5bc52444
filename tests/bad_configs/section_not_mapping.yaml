# expect: supervisor: must be a mapping of keys (got 5)
supervisor: 5
