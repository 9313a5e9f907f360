name: default-12
parts:
  abdomen:
    parent: null
    joint: [0.0, 0.0, 1.02]
    dof: [tx, ty, tz, rx, ry, rz]
    shape: {kind: mesh, path: meshes/abdomen.ply}
    markers:
      abdomen_origin: [0.0, 0.0, 0.0]
  chest:
    parent: abdomen
    joint: [0.0, 0.0, 0.13]
    dof: [rx, ry, rz]
    shape: {kind: mesh, path: meshes/chest.ply}
    markers:
      spine: [0.0, 0.0, 0.0]
      neck: [0.0, 0.0, 0.31]
  head:
    parent: chest
    joint: [0.0, 0.0, 0.31]
    dof: [rx, ry, rz]
    shape: {kind: mesh, path: meshes/head.ply}
    markers:
      head_base: [0.0, 0.0, 0.0]
      head_top: [0.01, 0.0, 0.29]
  upper_arm_r:
    parent: chest
    joint: [0.0, -0.195, 0.27]
    dof: [rx, ry, rz]
    shape: {kind: mesh, path: meshes/upper_arm_r.ply}
    markers:
      shoulder_r: [0.0, 0.0, 0.0]
  forearm_r:
    parent: upper_arm_r
    joint: [0.0, 0.0, -0.29]
    dof: [rx, ry, rz]
    shape: {kind: mesh, path: meshes/forearm_r.ply}
    markers:
      elbow_r: [0.0, 0.0, 0.0]
      wrist_r: [0.0, 0.0, -0.25]
      hand_r: [0.0, 0.0, -0.38]
  upper_arm_l:
    parent: chest
    joint: [0.0, 0.195, 0.27]
    dof: [rx, ry, rz]
    shape: {kind: mesh, path: meshes/upper_arm_l.ply}
    markers:
      shoulder_l: [0.0, 0.0, 0.0]
  forearm_l:
    parent: upper_arm_l
    joint: [0.0, 0.0, -0.29]
    dof: [rx, ry, rz]
    shape: {kind: mesh, path: meshes/forearm_l.ply}
    markers:
      elbow_l: [0.0, 0.0, 0.0]
      wrist_l: [0.0, 0.0, -0.25]
      hand_l: [0.0, 0.0, -0.38]
  waist:
    parent: abdomen
    joint: [0.0, 0.0, -0.02]
    dof: [rx, ry, rz]
    shape: {kind: mesh, path: meshes/waist.ply}
    markers:
      pelvis: [0.0, 0.0, -0.1]
  thigh_r:
    parent: waist
    joint: [0.0, -0.09, -0.12]
    dof: [rx, ry, rz]
    shape: {kind: mesh, path: meshes/thigh_r.ply}
    markers:
      hip_r: [0.0, 0.0, 0.0]
  shin_r:
    parent: thigh_r
    joint: [0.0, 0.0, -0.43]
    dof: [rx, ry, rz]
    shape: {kind: mesh, path: meshes/shin_r.ply}
    markers:
      knee_r: [0.0, 0.0, 0.0]
      ankle_r: [0.0, 0.0, -0.39]
      foot_r: [0.16, 0.0, -0.44]
  thigh_l:
    parent: waist
    joint: [0.0, 0.09, -0.12]
    dof: [rx, ry, rz]
    shape: {kind: mesh, path: meshes/thigh_l.ply}
    markers:
      hip_l: [0.0, 0.0, 0.0]
  shin_l:
    parent: thigh_l
    joint: [0.0, 0.0, -0.43]
    dof: [rx, ry, rz]
    shape: {kind: mesh, path: meshes/shin_l.ply}
    markers:
      knee_l: [0.0, 0.0, 0.0]
      ankle_l: [0.0, 0.0, -0.39]
      foot_l: [0.16, 0.0, -0.44]
