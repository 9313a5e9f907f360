# A heavier adult of 1.90 m: the default 12-part body taller and 15 % thicker.
# Derived from body_default.yaml (1.75 m): every length (joints, shape ends and
# centres, markers, head/hand ellipsoids, feet) x 1.0857, limb and trunk radii
# x 1.2486. Standing height 1.90 m (head top), soles on the floor (z = 0)
# in the rest pose; same 12 parts, joints and 39 motion parameters.
name: large-12
parts:
  abdomen:
    parent: null
    joint: [0.0, 0.0, 1.10743]
    dof: [tx, ty, tz, rx, ry, rz]
    shape: {kind: tapered_cylinder, from: [0.0, 0.0, -0.02171], to: [0.0, 0.0, 0.14114], radius_from: 0.16856, radius_to: 0.1748, scale: [0.72, 1.0]}
    markers: {abdomen_origin: [0.0, 0.0, 0.0]}
  chest:
    parent: abdomen
    joint: [0.0, 0.0, 0.14114]
    dof: [rx, ry, rz]
    shape: {kind: tapered_cylinder, from: [0.0, 0.0, 0.0], to: [0.0, 0.0, 0.32571], radius_from: 0.1748, radius_to: 0.2185, scale: [0.68, 1.0]}
    markers: {spine: [0.0, 0.0, 0.0], neck: [0.0, 0.0, 0.33657]}
  head:
    parent: chest
    joint: [0.0, 0.0, 0.33657]
    dof: [rx, ry, rz]
    shape:
      - {kind: capsule, from: [0.0, 0.0, 0.0], to: [0.0, 0.0, 0.06514], radius: 0.06867}
      - {kind: ellipsoid, center: [0.01086, 0.0, 0.18457], radii: [0.10857, 0.08903, 0.13029]}
    markers: {head_base: [0.0, 0.0, 0.0], head_top: [0.01086, 0.0, 0.31486]}
  upper_arm_r:
    parent: chest
    joint: [0.0, -0.21171, 0.29314]
    dof: [rx, ry, rz]
    shape: {kind: tapered_cylinder, from: [0.0, 0.0, 0.0], to: [0.0, 0.0, -0.304], radius_from: 0.06493, radius_to: 0.05244}
    markers: {shoulder_r: [0.0, 0.0, 0.0]}
  forearm_r:
    parent: upper_arm_r
    joint: [0.0, 0.0, -0.31486]
    dof: [rx, ry, rz]
    shape:
      - {kind: tapered_cylinder, from: [0.0, 0.0, 0.0], to: [0.0, 0.0, -0.27143], radius_from: 0.05244, radius_to: 0.03746}
      - {kind: ellipsoid, center: [0.0, 0.0, -0.33657], radii: [0.0304, 0.04886, 0.08143]}
    markers: {elbow_r: [0.0, 0.0, 0.0], wrist_r: [0.0, 0.0, -0.27143], hand_r: [0.0, 0.0, -0.41257]}
  upper_arm_l:
    parent: chest
    joint: [0.0, 0.21171, 0.29314]
    dof: [rx, ry, rz]
    shape: {kind: tapered_cylinder, from: [0.0, 0.0, 0.0], to: [0.0, 0.0, -0.304], radius_from: 0.06493, radius_to: 0.05244}
    markers: {shoulder_l: [0.0, 0.0, 0.0]}
  forearm_l:
    parent: upper_arm_l
    joint: [0.0, 0.0, -0.31486]
    dof: [rx, ry, rz]
    shape:
      - {kind: tapered_cylinder, from: [0.0, 0.0, 0.0], to: [0.0, 0.0, -0.27143], radius_from: 0.05244, radius_to: 0.03746}
      - {kind: ellipsoid, center: [0.0, 0.0, -0.33657], radii: [0.0304, 0.04886, 0.08143]}
    markers: {elbow_l: [0.0, 0.0, 0.0], wrist_l: [0.0, 0.0, -0.27143], hand_l: [0.0, 0.0, -0.41257]}
  waist:
    parent: abdomen
    joint: [0.0, 0.0, -0.02171]
    dof: [rx, ry, rz]
    shape: {kind: tapered_cylinder, from: [0.0, 0.0, 0.0], to: [0.0, 0.0, -0.18457], radius_from: 0.16856, radius_to: 0.19353, scale: [0.75, 1.0]}
    markers: {pelvis: [0.0, 0.0, -0.10857]}
  thigh_r:
    parent: waist
    joint: [0.0, -0.09771, -0.13029]
    dof: [rx, ry, rz]
    shape: {kind: tapered_cylinder, from: [0.0, 0.0, 0.0], to: [0.0, 0.0, -0.456], radius_from: 0.09364, radius_to: 0.06493}
    markers: {hip_r: [0.0, 0.0, 0.0]}
  shin_r:
    parent: thigh_r
    joint: [0.0, 0.0, -0.46686]
    dof: [rx, ry, rz]
    shape:
      - {kind: tapered_cylinder, from: [0.0, 0.0, 0.0], to: [0.0, 0.0, -0.42343], radius_from: 0.06243, radius_to: 0.0437}
      - {kind: box, center: [0.05429, 0.0, -0.456], extents: [0.23886, 0.09229, 0.06514]}
    markers: {knee_r: [0.0, 0.0, 0.0], ankle_r: [0.0, 0.0, -0.42343], foot_r: [0.17371, 0.0, -0.47771]}
  thigh_l:
    parent: waist
    joint: [0.0, 0.09771, -0.13029]
    dof: [rx, ry, rz]
    shape: {kind: tapered_cylinder, from: [0.0, 0.0, 0.0], to: [0.0, 0.0, -0.456], radius_from: 0.09364, radius_to: 0.06493}
    markers: {hip_l: [0.0, 0.0, 0.0]}
  shin_l:
    parent: thigh_l
    joint: [0.0, 0.0, -0.46686]
    dof: [rx, ry, rz]
    shape:
      - {kind: tapered_cylinder, from: [0.0, 0.0, 0.0], to: [0.0, 0.0, -0.42343], radius_from: 0.06243, radius_to: 0.0437}
      - {kind: box, center: [0.05429, 0.0, -0.456], extents: [0.23886, 0.09229, 0.06514]}
    markers: {knee_l: [0.0, 0.0, 0.0], ankle_l: [0.0, 0.0, -0.42343], foot_l: [0.17371, 0.0, -0.47771]}
