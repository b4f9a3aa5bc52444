# expect: loop.time_scale: only the sim transport can run faster or slower than real time
# expect: target.view_file: required with transport.kind 'mavlink'
loop:
  time_scale: 5
transport:
  kind: mavlink
