# expect: transport.kind: required key is missing (one of sim, can, mavlink)
transport:
  seed: 3
