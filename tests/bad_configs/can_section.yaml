# expect: transport.can.port: input should be less than or equal to 65535 (got 70000)
# expect: transport.can.channel: string should have at least 1 character (got '')
# expect: transport.bearing_udp.hosts: unknown key; did you mean 'host'?
transport:
  kind: can
  can:
    channel: ""
    port: 70000
  bearing_udp:
    hosts: 127.0.0.1
target:
  view_file: target.json
