fps: 30.0
layout:
  kind: quad
  tiles: [cam1, cam2, cam3, cam4]
cameras:
  cam1:
    size: [320, 240]
  cam2:
    size: [320, 240]
  cam3:
    size: [320, 240]
  cam4:
    size: [320, 240]
