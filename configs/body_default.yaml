# The paper's 12-part articulated body (section 2.1, Fig. 1-2) for an adult of
# about 1.75 m. Rest pose: standing, arms along the sides, facing +x, the
# subject's left towards +y, up +z (CONVENTIONS.md section 2). Every part frame
# sits at its joint centre; vertices, joints and markers in metres.
# 6 + 11 x 3 = 39 motion parameters, as in the paper's pitching experiment.
name: default-12
parts:
  abdomen:
    parent: null
    joint: [0.0, 0.0, 1.02]          # navel height, world
    dof: [tx, ty, tz, rx, ry, rz]
    shape: {kind: tapered_cylinder, from: [0, 0, -0.02], to: [0, 0, 0.13], radius_from: 0.135, radius_to: 0.14, scale: [0.72, 1.0]}
    markers: {abdomen_origin: [0, 0, 0]}
  chest:
    parent: abdomen
    joint: [0.0, 0.0, 0.13]
    dof: [rx, ry, rz]
    shape: {kind: tapered_cylinder, from: [0, 0, 0.0], to: [0, 0, 0.30], radius_from: 0.14, radius_to: 0.175, scale: [0.68, 1.0]}
    markers: {spine: [0, 0, 0], neck: [0, 0, 0.31]}
  head:
    parent: chest
    joint: [0.0, 0.0, 0.31]
    dof: [rx, ry, rz]
    shape:
      - {kind: capsule, from: [0, 0, 0.0], to: [0, 0, 0.06], radius: 0.055}
      - {kind: ellipsoid, center: [0.01, 0, 0.17], radii: [0.10, 0.082, 0.12]}
    markers: {head_base: [0, 0, 0], head_top: [0.01, 0, 0.29]}
  upper_arm_r:
    parent: chest
    joint: [0.0, -0.195, 0.27]
    dof: [rx, ry, rz]
    shape: {kind: tapered_cylinder, from: [0, 0, 0.0], to: [0, 0, -0.28], radius_from: 0.052, radius_to: 0.042}
    markers: {shoulder_r: [0, 0, 0]}
  forearm_r:
    parent: upper_arm_r
    joint: [0.0, 0.0, -0.29]
    dof: [rx, ry, rz]
    shape:
      - {kind: tapered_cylinder, from: [0, 0, 0.0], to: [0, 0, -0.25], radius_from: 0.042, radius_to: 0.03}
      - {kind: ellipsoid, center: [0, 0, -0.31], radii: [0.028, 0.045, 0.075]}
    markers: {elbow_r: [0, 0, 0], wrist_r: [0, 0, -0.25], hand_r: [0, 0, -0.38]}
  upper_arm_l:
    parent: chest
    joint: [0.0, 0.195, 0.27]
    dof: [rx, ry, rz]
    shape: {kind: tapered_cylinder, from: [0, 0, 0.0], to: [0, 0, -0.28], radius_from: 0.052, radius_to: 0.042}
    markers: {shoulder_l: [0, 0, 0]}
  forearm_l:
    parent: upper_arm_l
    joint: [0.0, 0.0, -0.29]
    dof: [rx, ry, rz]
    shape:
      - {kind: tapered_cylinder, from: [0, 0, 0.0], to: [0, 0, -0.25], radius_from: 0.042, radius_to: 0.03}
      - {kind: ellipsoid, center: [0, 0, -0.31], radii: [0.028, 0.045, 0.075]}
    markers: {elbow_l: [0, 0, 0], wrist_l: [0, 0, -0.25], hand_l: [0, 0, -0.38]}
  waist:
    parent: abdomen
    joint: [0.0, 0.0, -0.02]
    dof: [rx, ry, rz]
    shape: {kind: tapered_cylinder, from: [0, 0, 0.0], to: [0, 0, -0.17], radius_from: 0.135, radius_to: 0.155, scale: [0.75, 1.0]}
    markers: {pelvis: [0, 0, -0.10]}
  thigh_r:
    parent: waist
    joint: [0.0, -0.09, -0.12]
    dof: [rx, ry, rz]
    shape: {kind: tapered_cylinder, from: [0, 0, 0.0], to: [0, 0, -0.42], radius_from: 0.075, radius_to: 0.052}
    markers: {hip_r: [0, 0, 0]}
  shin_r:
    parent: thigh_r
    joint: [0.0, 0.0, -0.43]
    dof: [rx, ry, rz]
    shape:
      - {kind: tapered_cylinder, from: [0, 0, 0.0], to: [0, 0, -0.39], radius_from: 0.05, radius_to: 0.035}
      - {kind: box, center: [0.05, 0, -0.42], extents: [0.22, 0.085, 0.06]}
    markers: {knee_r: [0, 0, 0], ankle_r: [0, 0, -0.39], foot_r: [0.16, 0, -0.44]}
  thigh_l:
    parent: waist
    joint: [0.0, 0.09, -0.12]
    dof: [rx, ry, rz]
    shape: {kind: tapered_cylinder, from: [0, 0, 0.0], to: [0, 0, -0.42], radius_from: 0.075, radius_to: 0.052}
    markers: {hip_l: [0, 0, 0]}
  shin_l:
    parent: thigh_l
    joint: [0.0, 0.0, -0.43]
    dof: [rx, ry, rz]
    shape:
      - {kind: tapered_cylinder, from: [0, 0, 0.0], to: [0, 0, -0.39], radius_from: 0.05, radius_to: 0.035}
      - {kind: box, center: [0.05, 0, -0.42], extents: [0.22, 0.085, 0.06]}
    markers: {knee_l: [0, 0, 0], ankle_l: [0, 0, -0.39], foot_l: [0.16, 0, -0.44]}
