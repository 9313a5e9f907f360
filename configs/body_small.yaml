# A slimmer adult of 1.60 m: the default 12-part body shorter and 10 % slimmer.
# Derived from body_default.yaml (1.75 m): every length (joints, shape ends and
# centres, markers, head/hand ellipsoids, feet) x 0.9143, limb and trunk radii
# x 0.8229. Standing height 1.60 m (head top), soles on the floor (z = 0)
# in the rest pose; same 12 parts, joints and 39 motion parameters.
name: small-12
parts:
  abdomen:
    parent: null
    joint: [0.0, 0.0, 0.93257]
    dof: [tx, ty, tz, rx, ry, rz]
    shape: {kind: tapered_cylinder, from: [0.0, 0.0, -0.01829], to: [0.0, 0.0, 0.11886], radius_from: 0.11109, radius_to: 0.1152, scale: [0.72, 1.0]}
    markers: {abdomen_origin: [0.0, 0.0, 0.0]}
  chest:
    parent: abdomen
    joint: [0.0, 0.0, 0.11886]
    dof: [rx, ry, rz]
    shape: {kind: tapered_cylinder, from: [0.0, 0.0, 0.0], to: [0.0, 0.0, 0.27429], radius_from: 0.1152, radius_to: 0.144, scale: [0.68, 1.0]}
    markers: {spine: [0.0, 0.0, 0.0], neck: [0.0, 0.0, 0.28343]}
  head:
    parent: chest
    joint: [0.0, 0.0, 0.28343]
    dof: [rx, ry, rz]
    shape:
      - {kind: capsule, from: [0.0, 0.0, 0.0], to: [0.0, 0.0, 0.05486], radius: 0.04526}
      - {kind: ellipsoid, center: [0.00914, 0.0, 0.15543], radii: [0.09143, 0.07497, 0.10971]}
    markers: {head_base: [0.0, 0.0, 0.0], head_top: [0.00914, 0.0, 0.26514]}
  upper_arm_r:
    parent: chest
    joint: [0.0, -0.17829, 0.24686]
    dof: [rx, ry, rz]
    shape: {kind: tapered_cylinder, from: [0.0, 0.0, 0.0], to: [0.0, 0.0, -0.256], radius_from: 0.04279, radius_to: 0.03456}
    markers: {shoulder_r: [0.0, 0.0, 0.0]}
  forearm_r:
    parent: upper_arm_r
    joint: [0.0, 0.0, -0.26514]
    dof: [rx, ry, rz]
    shape:
      - {kind: tapered_cylinder, from: [0.0, 0.0, 0.0], to: [0.0, 0.0, -0.22857], radius_from: 0.03456, radius_to: 0.02469}
      - {kind: ellipsoid, center: [0.0, 0.0, -0.28343], radii: [0.0256, 0.04114, 0.06857]}
    markers: {elbow_r: [0.0, 0.0, 0.0], wrist_r: [0.0, 0.0, -0.22857], hand_r: [0.0, 0.0, -0.34743]}
  upper_arm_l:
    parent: chest
    joint: [0.0, 0.17829, 0.24686]
    dof: [rx, ry, rz]
    shape: {kind: tapered_cylinder, from: [0.0, 0.0, 0.0], to: [0.0, 0.0, -0.256], radius_from: 0.04279, radius_to: 0.03456}
    markers: {shoulder_l: [0.0, 0.0, 0.0]}
  forearm_l:
    parent: upper_arm_l
    joint: [0.0, 0.0, -0.26514]
    dof: [rx, ry, rz]
    shape:
      - {kind: tapered_cylinder, from: [0.0, 0.0, 0.0], to: [0.0, 0.0, -0.22857], radius_from: 0.03456, radius_to: 0.02469}
      - {kind: ellipsoid, center: [0.0, 0.0, -0.28343], radii: [0.0256, 0.04114, 0.06857]}
    markers: {elbow_l: [0.0, 0.0, 0.0], wrist_l: [0.0, 0.0, -0.22857], hand_l: [0.0, 0.0, -0.34743]}
  waist:
    parent: abdomen
    joint: [0.0, 0.0, -0.01829]
    dof: [rx, ry, rz]
    shape: {kind: tapered_cylinder, from: [0.0, 0.0, 0.0], to: [0.0, 0.0, -0.15543], radius_from: 0.11109, radius_to: 0.12754, scale: [0.75, 1.0]}
    markers: {pelvis: [0.0, 0.0, -0.09143]}
  thigh_r:
    parent: waist
    joint: [0.0, -0.08229, -0.10971]
    dof: [rx, ry, rz]
    shape: {kind: tapered_cylinder, from: [0.0, 0.0, 0.0], to: [0.0, 0.0, -0.384], radius_from: 0.06171, radius_to: 0.04279}
    markers: {hip_r: [0.0, 0.0, 0.0]}
  shin_r:
    parent: thigh_r
    joint: [0.0, 0.0, -0.39314]
    dof: [rx, ry, rz]
    shape:
      - {kind: tapered_cylinder, from: [0.0, 0.0, 0.0], to: [0.0, 0.0, -0.35657], radius_from: 0.04114, radius_to: 0.0288}
      - {kind: box, center: [0.04571, 0.0, -0.384], extents: [0.20114, 0.07771, 0.05486]}
    markers: {knee_r: [0.0, 0.0, 0.0], ankle_r: [0.0, 0.0, -0.35657], foot_r: [0.14629, 0.0, -0.40229]}
  thigh_l:
    parent: waist
    joint: [0.0, 0.08229, -0.10971]
    dof: [rx, ry, rz]
    shape: {kind: tapered_cylinder, from: [0.0, 0.0, 0.0], to: [0.0, 0.0, -0.384], radius_from: 0.06171, radius_to: 0.04279}
    markers: {hip_l: [0.0, 0.0, 0.0]}
  shin_l:
    parent: thigh_l
    joint: [0.0, 0.0, -0.39314]
    dof: [rx, ry, rz]
    shape:
      - {kind: tapered_cylinder, from: [0.0, 0.0, 0.0], to: [0.0, 0.0, -0.35657], radius_from: 0.04114, radius_to: 0.0288}
      - {kind: box, center: [0.04571, 0.0, -0.384], extents: [0.20114, 0.07771, 0.05486]}
    markers: {knee_l: [0.0, 0.0, 0.0], ankle_l: [0.0, 0.0, -0.35657], foot_l: [0.14629, 0.0, -0.40229]}
