# expect: transport.kind: must be one of sim, can, mavlink (got 'serial')
transport:
  kind: serial
