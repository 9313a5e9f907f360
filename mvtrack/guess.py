"""Pose guesses a user can write: a pose file, or a short description.

A description (YAML file or command-line options) never asks for rotation
matrices::

    at: [0.4, -0.2]          # floor position x, y (m) of the root (abdomen) frame
    heading: 30              # degrees about world +z; 0 = facing +x (the rest pose)
    preset: walking          # standing | arms-out | t-pose | walking
    root_height: 1.0         # optional: z of the root (m); default: lowest point on the floor
    joints:                  # optional: per-part angles in degrees, replacing the preset's
      upper_arm_r: {rx: 0, ry: -30, rz: 0}

Per-part angles are rotations about the part's own axes (at rest every part
frame is parallel to the world: x forward, y to the subject's left, z up),
composed intrinsically in the order x, y, z: ``R_local = Rx(rx) Ry(ry) Rz(rz)``.
Missing angles are 0. For the root (``abdomen``) they apply after the heading:
``R_world_root = Rz(heading) R_local``.

Examples of the sign conventions: ``upper_arm_l: {rx: 90}`` raises the left
arm sideways to the horizontal (``upper_arm_r`` needs ``rx: -90``);
``thigh_r: {ry: -30}`` swings the right leg forwards; ``shin_r: {ry: 30}``
bends the knee; ``forearm_l: {ry: -90}`` bends the elbow forwards.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field

import numpy as np

from .body import Body
from .errors import ConfigError, InputError
from .kinematics import Pose, forward_kinematics, pose_from_world
from .rotations import rot_x, rot_y, rot_z
from .schema import Node, load_yaml, parse_yaml

log = logging.getLogger(__name__)

#: Height of the floor (world z, m) that the lowest body point is put on.
FLOOR_Z = 0.0
#: Angle names accepted per joint, in composition order.
ANGLE_KEYS = ("rx", "ry", "rz")
#: Largest accepted joint angle magnitude (deg); anything beyond is a typo.
MAX_ANGLE_DEG = 360.0

#: Named presets: part -> (rx, ry, rz) in degrees (parts absent stay at rest).
#: Written for the default 12-part body; parts a body lacks are ignored.
PRESETS: dict[str, dict[str, tuple[float, float, float]]] = {
    "standing": {},
    "arms-out": {"upper_arm_r": (-45.0, 0.0, 0.0), "upper_arm_l": (45.0, 0.0, 0.0)},
    "t-pose": {"upper_arm_r": (-90.0, 0.0, 0.0), "upper_arm_l": (90.0, 0.0, 0.0)},
    "walking": {"thigh_r": (0.0, -20.0, 0.0), "shin_r": (0.0, 10.0, 0.0),
                "thigh_l": (0.0, 15.0, 0.0), "shin_l": (0.0, 20.0, 0.0),
                "upper_arm_r": (0.0, 15.0, 0.0), "forearm_r": (0.0, -15.0, 0.0),
                "upper_arm_l": (0.0, -15.0, 0.0), "forearm_l": (0.0, -15.0, 0.0)},
}
PRESET_NAMES = tuple(PRESETS)
GUESS_KEYS = ("at", "heading", "preset", "root_height", "joints")
#: File name endings read as pose files (anything else is a YAML description).
POSE_FILE_SUFFIXES = (".jsonl", ".json")


@dataclass(frozen=True)
class GuessSpec:
    """A pose described by a few numbers.

    Attributes:
        at: (x, y) floor position of the root frame (m), or None for the
            body's rest position.
        heading_deg: rotation about world +z (deg), 0 = facing +x.
        preset: one of :data:`PRESET_NAMES`.
        root_height: z of the root frame (m), or None to put the lowest
            point of the body on the floor.
        joints: part -> (rx, ry, rz) degrees, replacing the preset's angles.
    """

    at: tuple[float, float] | None = None
    heading_deg: float = 0.0
    preset: str = "standing"
    root_height: float | None = None
    joints: dict[str, tuple[float, float, float]] = field(default_factory=dict)

    def replace(self, **kw) -> "GuessSpec":
        from dataclasses import replace

        return replace(self, **kw)


def euler_xyz_deg(angles_deg) -> np.ndarray:
    """(rx, ry, rz) degrees -> (3, 3) ``Rx(rx) @ Ry(ry) @ Rz(rz)``."""
    rx, ry, rz = np.deg2rad(np.asarray(angles_deg, float))
    return rot_x(rx) @ rot_y(ry) @ rot_z(rz)


def pose_from_spec(body: Body, spec: GuessSpec) -> Pose:
    """Turn a description into a :class:`Pose` of ``body``.

    Raises InputError for a part the body does not have or an unknown preset.
    """
    if spec.preset not in PRESETS:
        raise InputError(f"unknown preset {spec.preset!r} (choose from {', '.join(PRESET_NAMES)})")
    for name in spec.joints:
        if name not in body.index:
            raise InputError(f"joint angles for unknown part {name!r} (the body has {', '.join(body.names)})")
    angles = {k: v for k, v in PRESETS[spec.preset].items() if k in body.index}
    angles.update(spec.joints)
    P = len(body.parts)
    R = np.tile(np.eye(3), (P, 1, 1))
    for name, a in angles.items():
        R[body.index[name]] = euler_xyz_deg(a)
    root = int(np.flatnonzero(body.parent_index < 0)[0])
    R[root] = rot_z(np.deg2rad(spec.heading_deg)) @ R[root]
    rest = np.asarray(body.parts[root].joint, float)
    xy = rest[:2] if spec.at is None else np.asarray(spec.at, float)
    if spec.root_height is not None:
        return Pose(R, np.array([xy[0], xy[1], spec.root_height]))
    pose = Pose(R, np.array([xy[0], xy[1], 0.0]))
    lowest = lowest_point_z(body, pose)
    return Pose(R, np.array([xy[0], xy[1], FLOOR_Z - lowest]))


def lowest_point_z(body: Body, pose: Pose) -> float:
    """Smallest world z (m) of any mesh vertex of ``body`` in ``pose``."""
    T = forward_kinematics(body, pose)
    return float(min((p.vertices @ T[j, :3, :3].T + T[j, :3, 3])[:, 2].min()
                     for j, p in enumerate(body.parts) if len(p.vertices)))


# ---------------------------------------------------------------------------
# descriptions from YAML and the command line


def spec_from_node(root: Node) -> GuessSpec:
    """Validate a guess description (strict; errors carry the key path)."""
    root.mapping(optional=GUESS_KEYS)
    at = None
    if root.has("at"):
        at_arr = root["at"].array((2,))
        at = (float(at_arr[0]), float(at_arr[1]))
    heading = root["heading"].float(min=-MAX_ANGLE_DEG, max=MAX_ANGLE_DEG) if root.has("heading") else 0.0
    preset = root["preset"].str(PRESET_NAMES) if root.has("preset") else "standing"
    height = root["root_height"].float(positive=True) if root.has("root_height") else None
    joints: dict[str, tuple[float, float, float]] = {}
    if root.has("joints"):
        jn = root["joints"]
        for name, node in jn.items():
            node.mapping(optional=ANGLE_KEYS)
            joints[name] = tuple(node[k].float(min=-MAX_ANGLE_DEG, max=MAX_ANGLE_DEG) if node.has(k) else 0.0
                                 for k in ANGLE_KEYS)
    return GuessSpec(at=at, heading_deg=heading, preset=preset, root_height=height, joints=joints)


def load_spec(path: str | os.PathLike) -> GuessSpec:
    root = load_yaml(path)
    if root.value is None:
        return GuessSpec()
    return spec_from_node(root)


def parse_spec(text: str, source: str = "guess.yaml") -> GuessSpec:
    root = parse_yaml(text, source)
    if root.value is None:
        return GuessSpec()
    return spec_from_node(root)


def parse_at(text: str, option: str = "--at") -> tuple[float, float]:
    """``"x,y"`` -> (x, y); ConfigError naming the option otherwise."""
    parts = [p.strip() for p in str(text).split(",")]
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        vals = []
    if len(vals) != 2 or not np.all(np.isfinite(vals)):
        raise ConfigError("command line", option, f"expected x,y in metres, got {text!r}")
    return vals[0], vals[1]


def check_spec_for_body(spec: GuessSpec, body: Body, source: str = "guess") -> None:
    """ConfigError naming ``joints.<part>`` for a part the body lacks."""
    for name in spec.joints:
        if name not in body.index:
            raise ConfigError(source, f"joints.{name}", f"unknown part (the body has {', '.join(body.names)})")


def is_pose_file(path: str | os.PathLike) -> bool:
    return os.fspath(path).lower().endswith(POSE_FILE_SUFFIXES)


def pose_from_pose_file(body: Body, path: str | os.PathLike, frame: int | None = None) -> Pose:
    """The pose of ``frame`` in a pose file (the first line if it has no such frame)."""
    from .posefile import read_poses

    frames = read_poses(path)
    if not frames:
        raise InputError(f"{os.fspath(path)}: no frame in the file")
    chosen = frames[0]
    if frame is not None:
        match = [f for f in frames if f.frame == frame]
        if match:
            chosen = match[0]
        elif len(frames) > 1:
            log.info("%s: no frame %d, using its first line (frame %d)", os.fspath(path), frame, chosen.frame)
    return pose_from_world(body, chosen.T_array(body, os.fspath(path)))


def load_guess(body: Body, path: str | os.PathLike | None = None, frame: int | None = None,
               overrides: dict | None = None) -> Pose:
    """A guess from a pose file or YAML description, with command-line overrides.

    Args:
        path: a pose file (``.jsonl``/``.json``), a YAML description, or None.
        frame: the video frame being fitted (chooses the line of a pose file).
        overrides: GuessSpec fields given on the command line (``at``,
            ``heading_deg``, ``preset``, ``root_height``); for a pose file
            ``at`` and ``heading_deg`` move/turn the whole pose about the
            vertical axis through its root.
    """
    overrides = {k: v for k, v in (overrides or {}).items() if v is not None}
    if path is not None and is_pose_file(path):
        pose = pose_from_pose_file(body, path, frame)
        if "preset" in overrides or "root_height" in overrides:
            raise InputError("--preset and --root-height cannot be combined with a pose file guess")
        return place_pose(body, pose, overrides.get("at"), overrides.get("heading_deg"))
    spec = load_spec(path) if path is not None else GuessSpec()
    if path is not None:
        check_spec_for_body(spec, body, os.path.basename(os.fspath(path)))
    return pose_from_spec(body, spec.replace(**overrides))


def place_pose(body: Body, pose: Pose, at: tuple[float, float] | None = None,
               turn_deg: float | None = None) -> Pose:
    """Turn a pose by ``turn_deg`` about the vertical through its root, then move its root to ``at``."""
    R = pose.R_local.copy()
    t = pose.t_root.copy()
    if turn_deg:
        root = int(np.flatnonzero(body.parent_index < 0)[0])
        R[root] = rot_z(np.deg2rad(turn_deg)) @ R[root]
    if at is not None:
        t[:2] = at
    return Pose(R, t)
