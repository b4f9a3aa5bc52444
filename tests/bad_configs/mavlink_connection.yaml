# expect: transport.mavlink.connection: connection 'udp:localhost' is not udpin:HOST:PORT
transport:
  kind: mavlink
  mavlink:
    connection: "udp:localhost"
target:
  view_file: target.json
