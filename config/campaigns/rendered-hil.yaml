# Issue 14's rendered-camera goal: `tt1d hil --camera rendered` across processes over CAN
# (the firmware loop and the renderer in the worker, hil_sim.can_node beside it), 10 start
# poses drawn uniformly by area 0.8-2.0 m from the target (inside the rendered room's
# posts at 2.5-5 m), any heading; the room preset's gains, phi1 estimated, time scale 2
# (the rendered camera's limit), the loop at 30 Hz as in config/hil-can.yaml (what plain
# `tt1d hil` runs). The bearings come from the images, so the sensor axes below do not reach
# the controller. Success: done within 2 cm and 0.3 deg. About 45 s of wall time per run
# (a homing takes 70-90 simulated s). Render and front end run on their own thread beside
# the loop, so a slow image is an old frame (a hold past loop.max_frame_age), never a
# stalled command (docs/hil.md, "Rendered camera"). tests/test_rendered_homing_full.py
# runs the third pose in CI.
#   tt1d campaign rendered-hil --out runs/rendered-hil --workers 1
name: rendered-hil
scale: room
strategy: aligned
tensor: bearings
phi1: estimated
rate_hz: 30
poses:
  random: {count: 10, radius_m: [0.8, 2.0], seed: 1}
noise_deg: [0.2]
outlier_ratio: [0.2]
landmarks: [60]
seeds: [0]
success: {position_m: 0.02, heading_deg: 0.3}
timeout_s: 300
transport: hil
hil: {link: can, time_scale: 2, camera: rendered}
