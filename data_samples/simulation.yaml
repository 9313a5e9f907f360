# mvtrack simulate settings (reproduce with the same seed)
motion: pitch
n_frames: 90
fps: 30.0
speed: 1.0
bvh_map: null
body: null
rig: null
n_cameras: 4
size:
- 320
- 240
radius: 4.0
height: 2.2
fov: 56.0
dist: null
layout: null
codec: mjpg
seed: 1
noise: 1.0
blur: 1
appearance:
  shading: lambert
  background: room
  texture_mode: outfit
  texture_image: null
calibration: chessboard
calib_frames: 40
floor_board: true
save_labels: false
background_frames: 10
backend: auto
