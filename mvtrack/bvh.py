"""BVH motion files: parsing and import onto the 12-part body.

BVH (Biovision Hierarchy) is the usual motion-capture exchange format: a
HIERARCHY of joints with OFFSETs (rest positions relative to the parent) and
CHANNELS, then MOTION lines of channel values. A joint's local transform is
``translate(offset + position channels) @ R``, where the rotation channels
compose in the listed order as intrinsic rotations (``Zrotation Xrotation
Yrotation`` is ``Rz Rx Ry``), angles in degrees. At rest (all channels zero)
every joint frame is parallel to the file's axes.

Import (:func:`bvh_to_poses`):

- Joints are mapped to the body's parts by a name map (:class:`BvhMap`, YAML,
  :data:`DEFAULT_NAMES` covers CMU, Mixamo, DAZ/Poser and mvtrack's own
  export); names compare case-insensitively, ignoring a ``prefix:`` and any
  non-alphanumerics. Unmapped parts keep their rest pose relative to their
  parent; the body's root part, if no name matches, follows the file's root joint.
- Axes: the file's up and forward axes (default y up, subject facing +z, the
  CMU convention) become the world's z and x; lengths scale so that the
  file's right leg (hip-knee-ankle, or hip-knee where the shin has no child
  joint) matches the body's, or by ``scale``.
- Orientation: a part's world rotation is the mapped joint's global rotation
  times a fixed *rest alignment*: the shortest rotation taking the part's
  rest bone direction (its z axis, up or down) onto the joint's rest bone
  direction (towards its children on the way to the joints of the part's
  descendants, their mean, else its only child), where it differs from ours by
  more than :data:`REST_SNAP_DEG`. So a T-pose file drives arms that hang
  at our rest.
- Position: the midpoint of the body's hip joints follows the file's hip
  joints (or the root part follows its joint); the clip is moved so that it
  starts at the origin and its lowest vertex touches the floor.
- Timing: resampled from the file's frame time to the requested rate with
  slerp (scipy's ``Slerp``) of every part's rotation and linear root position.

Pure functions except :func:`load_bvh` / :func:`load_bvh_map` (files).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field

import numpy as np

from .body import Body
from .errors import InputError
from .kinematics import Pose, pose_from_world
from .rotations import euler_to_matrix

#: Channel names of BVH files.
POSITION_CHANNELS = ("Xposition", "Yposition", "Zposition")
ROTATION_CHANNELS = ("Xrotation", "Yrotation", "Zrotation")
#: Shortest bone (file units) that defines a rest direction.
MIN_BONE = 1e-6
#: Default name candidates per part (first present wins), normalised on compare.
DEFAULT_NAMES: dict[str, tuple[str, ...]] = {
    "waist": ("Hips", "Hip", "Pelvis", "waist", "root"),
    "abdomen": ("LowerBack", "abdomen", "Spine", "Spine01", "spine_01", "Abdomen"),
    "chest": ("chest", "Spine2", "Spine1", "Chest", "UpperChest", "Spine02", "spine_02", "Thorax"),
    "head": ("head", "Head"),
    "upper_arm_r": ("upper_arm_r", "RightArm", "rShldr", "RightUpArm", "RightUpperArm", "R_UpperArm",
                    "upperarm_r", "RightShoulder1"),
    "forearm_r": ("forearm_r", "RightForeArm", "rForeArm", "RightLowArm", "RightLowerArm", "R_Forearm",
                  "lowerarm_r", "RightElbow"),
    "upper_arm_l": ("upper_arm_l", "LeftArm", "lShldr", "LeftUpArm", "LeftUpperArm", "L_UpperArm",
                    "upperarm_l", "LeftShoulder1"),
    "forearm_l": ("forearm_l", "LeftForeArm", "lForeArm", "LeftLowArm", "LeftLowerArm", "L_Forearm",
                  "lowerarm_l", "LeftElbow"),
    "thigh_r": ("thigh_r", "RightUpLeg", "rThigh", "RightUpperLeg", "R_Thigh", "RightHip", "RightThigh"),
    "shin_r": ("shin_r", "RightLeg", "rShin", "RightLowLeg", "RightLowerLeg", "R_Calf", "calf_r",
               "RightKnee", "RightShin"),
    "thigh_l": ("thigh_l", "LeftUpLeg", "lThigh", "LeftUpperLeg", "L_Thigh", "LeftHip", "LeftThigh"),
    "shin_l": ("shin_l", "LeftLeg", "lShin", "LeftLowLeg", "LeftLowerLeg", "L_Calf", "calf_l",
               "LeftKnee", "LeftShin"),
}
#: Relative difference of frame rates treated as equal (BVH frame times are
#: rounded, e.g. 0.033333 for 30 frames/s); also the fraction of an output
#: frame interval by which the clip's last frame may fall short.
SAME_RATE_TOL = 1e-3
#: Rest bones closer than this (deg) to the part's own are taken as the same
#: bone (End Sites mark toes or finger tips, spines curve); farther ones (a
#: T-pose or A-pose arm) are aligned by the shortest rotation.
REST_SNAP_DEG = 30.0
#: Axis names of the ``up`` and ``forward`` settings.
AXES = ("x", "y", "z", "-x", "-y", "-z")
#: Ankle height above the sole (m) where a shin has no ankle marker (as motions).
DEFAULT_ANKLE_HEIGHT = 0.06


# ---------------------------------------------------------------------------
# parsing


@dataclass
class BvhJoint:
    """One joint of the hierarchy.

    ``end`` is the End Site offset (3,) of a leaf joint, else None;
    ``children`` the indices of child joints.
    """

    name: str
    parent: int
    offset: np.ndarray
    channels: tuple[str, ...]
    children: list[int] = field(default_factory=list)
    end: np.ndarray | None = None


@dataclass
class Bvh:
    """A parsed BVH file: joints (parents first), frame time (s), motion (F, channels)."""

    joints: list[BvhJoint]
    frame_time: float
    motion: np.ndarray
    source: str = "bvh"

    @property
    def names(self) -> list[str]:
        return [j.name for j in self.joints]

    @property
    def n_frames(self) -> int:
        return len(self.motion)

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    def channel_slices(self) -> list[slice]:
        out, k = [], 0
        for j in self.joints:
            out.append(slice(k, k + len(j.channels)))
            k += len(j.channels)
        return out


def _tokens(text: str):
    """(token, line number) pairs of the text."""
    for n, line in enumerate(text.splitlines(), 1):
        for tok in line.replace("{", " { ").replace("}", " } ").split():
            yield tok, n


def parse_bvh(text: str, source: str = "bvh") -> Bvh:
    """Parse BVH text; InputError naming ``source`` and the line at fault."""
    toks = list(_tokens(text))
    pos = 0

    def err(msg: str, at: int | None = None) -> InputError:
        line = toks[min(at if at is not None else pos, len(toks) - 1)][1] if toks else 1
        return InputError(f"{source}: line {line}: {msg}")

    def take(expect: str | None = None) -> str:
        nonlocal pos
        if pos >= len(toks):
            raise err(f"unexpected end of file (expected {expect or 'more'})", len(toks) - 1)
        tok = toks[pos][0]
        if expect is not None and tok.upper() != expect.upper():
            raise err(f"expected {expect!r}, got {tok!r}")
        pos += 1
        return tok

    def number() -> float:
        tok = take()
        try:
            v = float(tok)
        except ValueError:
            raise err(f"expected a number, got {tok!r}", pos - 1) from None
        if not np.isfinite(v):
            raise err(f"not a finite number: {tok!r}", pos - 1)
        return v

    joints: list[BvhJoint] = []

    def joint(parent: int, name: str) -> None:
        idx = len(joints)
        take("{")
        take("OFFSET")
        off = np.array([number(), number(), number()])
        channels: tuple[str, ...] = ()
        if pos < len(toks) and toks[pos][0].upper() == "CHANNELS":
            take("CHANNELS")
            at = pos
            n = number()
            if n != int(n) or not 0 <= n <= 6:
                raise err(f"CHANNELS: expected a count 0..6, got {toks[at][0]!r}", at)
            chans = []
            for _ in range(int(n)):
                c = take()
                canon = next((k for k in POSITION_CHANNELS + ROTATION_CHANNELS if k.lower() == c.lower()), None)
                if canon is None:
                    raise err(f"unknown channel {c!r} (expected X/Y/Z position/rotation)", pos - 1)
                chans.append(canon)
            if len(set(chans)) != len(chans):
                raise err(f"joint {name}: a channel is listed twice", at)
            channels = tuple(chans)
        joints.append(BvhJoint(name, parent, off, channels))
        if parent >= 0:
            joints[parent].children.append(idx)
        while True:
            if pos >= len(toks):
                raise err(f"joint {name}: missing '}}'", len(toks) - 1)
            tok = toks[pos][0]
            if tok == "}":
                take("}")
                return
            if tok.upper() == "JOINT":
                take()
                cname = take()
                if cname in ("{", "}"):
                    raise err("JOINT without a name", pos - 1)
                joint(idx, cname)
            elif tok.upper() == "END":
                take()
                take("Site")
                take("{")
                take("OFFSET")
                joints[idx].end = np.array([number(), number(), number()])
                take("}")
            else:
                raise err(f"joint {name}: unexpected {tok!r}")

    take("HIERARCHY")
    take("ROOT")
    root_name = take()
    joint(-1, root_name)
    if pos < len(toks) and toks[pos][0].upper() == "ROOT":
        raise err("a second ROOT: only one skeleton per file is supported")
    names = [j.name for j in joints]
    dup = next((n for n in names if names.count(n) > 1), None)
    if dup is not None:
        raise InputError(f"{source}: joint name {dup!r} appears twice")
    take("MOTION")
    take("Frames:")
    at = pos
    n_frames = number()
    if n_frames != int(n_frames) or n_frames < 1:
        raise err(f"Frames: expected a positive integer, got {toks[at][0]!r}", at)
    take("Frame")
    take("Time:")
    at = pos
    dt = number()
    if not dt > 0:
        raise err(f"Frame Time: expected a positive number of seconds, got {toks[at][0]!r}", at)
    n_ch = sum(len(j.channels) for j in joints)
    rest = toks[pos:]
    need = int(n_frames) * n_ch
    if len(rest) < need:
        have = len(rest) // n_ch if n_ch else 0
        raise err(f"MOTION: {int(n_frames)} frames of {n_ch} channels announced, "
                  f"only {have} complete frames present", len(toks) - 1)
    try:
        data = np.array([float(t) for t, _ in rest[:need]], float).reshape(int(n_frames), n_ch)
    except ValueError:
        bad = next(i for i, (t, _) in enumerate(rest[:need]) if not _is_float(t))
        raise err(f"MOTION: expected a number, got {rest[bad][0]!r}", pos + bad) from None
    if not np.all(np.isfinite(data)):
        raise InputError(f"{source}: MOTION: NaN or inf in the channel values")
    if len(rest) > need:
        raise err(f"MOTION: more values than {int(n_frames)} frames of {n_ch} channels", pos + need)
    return Bvh(joints, float(dt), data, source)


def _is_float(t: str) -> bool:
    try:
        float(t)
        return True
    except ValueError:
        return False


def load_bvh(path: str | os.PathLike) -> Bvh:
    """Read and parse a BVH file."""
    path = os.fspath(path)
    try:
        with open(path, "r", encoding="utf-8", errors="replace") as fh:
            text = fh.read()
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read: {exc.strerror}") from None
    return parse_bvh(text, path)


def global_transforms(bvh: Bvh, frames: np.ndarray | None = None) -> np.ndarray:
    """(F, J, 4, 4) global joint transforms in the file's axes and units.

    ``frames``: indices of the motion frames (default all).
    """
    data = bvh.motion if frames is None else bvh.motion[np.asarray(frames)]
    F, J = len(data), len(bvh.joints)
    G = np.zeros((F, J, 4, 4))
    G[:, :, 3, 3] = 1.0
    for j, (jt, sl) in enumerate(zip(bvh.joints, bvh.channel_slices())):
        vals = data[:, sl]
        t = np.tile(jt.offset, (F, 1))
        R = np.tile(np.eye(3), (F, 1, 1))
        rot_axes, rot_cols = [], []
        for k, c in enumerate(jt.channels):
            if c in POSITION_CHANNELS:
                t[:, POSITION_CHANNELS.index(c)] += vals[:, k]
            else:
                rot_axes.append(c[0].lower())
                rot_cols.append(k)
        if rot_axes:
            ang = np.radians(vals[:, rot_cols])
            R = _euler_batch(ang, "".join(rot_axes))
        L = np.zeros((F, 4, 4))
        L[:, :3, :3] = R
        L[:, :3, 3] = t
        L[:, 3, 3] = 1.0
        G[:, j] = L if jt.parent < 0 else G[:, jt.parent] @ L
    return G


def _euler_batch(ang: np.ndarray, order: str) -> np.ndarray:
    """(F, k) radians about the listed axes, intrinsic -> (F, 3, 3)."""
    from scipy.spatial.transform import Rotation

    if len(set(order)) == len(order) and len(order) in (1, 2, 3):
        return Rotation.from_euler(order.upper(), ang).as_matrix().reshape(len(ang), 3, 3)
    return np.stack([euler_to_matrix(a, order) for a in ang])


def rest_positions(bvh: Bvh) -> np.ndarray:
    """(J, 3) joint positions with every channel zero (the file's rest pose)."""
    P = np.zeros((len(bvh.joints), 3))
    for j, jt in enumerate(bvh.joints):
        P[j] = jt.offset if jt.parent < 0 else P[jt.parent] + jt.offset
    return P


# ---------------------------------------------------------------------------
# the name map


@dataclass
class BvhMap:
    """How a BVH skeleton drives the body.

    Attributes:
        parts: part -> candidate joint names (first present wins).
        ends: part -> joint name whose direction defines the rest bone
            (overrides the automatic choice), or "" for none (no alignment).
        up, forward: the file's up axis and the direction its subject faces
            at rest (``x y z -x -y -z``).
        scale: metres per file unit, or None (from the leg lengths).
    """

    parts: dict[str, tuple[str, ...]] = field(default_factory=lambda: dict(DEFAULT_NAMES))
    ends: dict[str, str] = field(default_factory=dict)
    up: str = "y"
    forward: str = "z"
    scale: float | None = None
    source: str = "default map"


def _axis_vec(a: str) -> np.ndarray:
    v = np.zeros(3)
    v["xyz".index(a[-1])] = -1.0 if a.startswith("-") else 1.0
    return v


def axes_matrix(up: str, forward: str) -> np.ndarray:
    """(3, 3) rotation taking file coordinates to the world (up -> z, forward -> x)."""
    U, Fw = _axis_vec(up), _axis_vec(forward)
    if abs(U @ Fw) > 0.5:
        raise InputError(f"BVH axes: up {up!r} and forward {forward!r} must be different axes")
    L = np.cross(U, Fw)
    return np.stack([Fw, L, U])


def load_bvh_map(path: str | os.PathLike) -> BvhMap:
    """Read a name map YAML::

        up: y              # optional, default y
        forward: z         # optional, default z
        scale: 0.01        # optional: metres per file unit (default: from leg lengths)
        parts:             # optional entries override the defaults
          abdomen: LowerBack              # a joint name
          chest: [Spine2, Spine1]         # or candidates
          head: {joint: Head, end: null}  # or a joint and the joint its rest bone points at
          waist: null                     # null: leave the part unmapped
    """
    from .schema import load_yaml

    root = load_yaml(path)
    root.mapping(optional=["up", "forward", "scale", "parts"])
    m = BvhMap(source=os.fspath(path))
    if root.has("up"):
        m.up = root["up"].str(AXES)
    if root.has("forward"):
        m.forward = root["forward"].str(AXES)
    if root.has("scale") and not root["scale"].is_null():
        m.scale = root["scale"].float(positive=True)
    axes_matrix(m.up, m.forward)
    if root.has("parts"):
        pn = root["parts"]
        pn.mapping()
        for name, node in pn.items():
            if name not in DEFAULT_NAMES:
                raise node.error(f"unknown part {name!r} (parts: {', '.join(DEFAULT_NAMES)})")
            if node.is_null():
                m.parts[name] = ()
            elif isinstance(node.value, str):
                m.parts[name] = (node.str(),)
            elif isinstance(node.value, list):
                m.parts[name] = tuple(n.str() for n in node.list(min_len=1))
            else:
                node.mapping(required=["joint"], optional=["end"])
                m.parts[name] = (node["joint"].str(),)
                if node.has("end"):
                    m.ends[name] = "" if node["end"].is_null() else node["end"].str()
    return m


def _norm_name(n: str) -> str:
    return re.sub(r"[^0-9a-z]", "", n.split(":")[-1].lower())


@dataclass(frozen=True)
class _Mapping:
    joint: dict[int, int]              # part index -> joint index
    end: dict[int, tuple[int, ...]]    # part -> joints the rest bone points at (mean); (-1,): End Site


def resolve_map(bvh: Bvh, body: Body, m: BvhMap) -> _Mapping:
    """Part -> joint assignment for this file; InputError if the root is not found."""
    lookup = {}
    for j, n in enumerate(bvh.names):
        lookup.setdefault(_norm_name(n), j)
    joint: dict[int, int] = {}
    used: set[int] = set()
    for pname, cands in m.parts.items():
        if pname not in body.index:
            continue
        for c in cands:
            j = lookup.get(_norm_name(c))
            if j is not None and j not in used:
                joint[body.index[pname]] = j
                used.add(j)
                break
    root = int(np.flatnonzero(body.parent_index < 0)[0])
    if root not in joint:
        # the body's root part follows the file's root joint (shared, e.g. with the
        # pelvis, when the file has no spine joint of its own)
        joint[root] = 0
    ends: dict[int, tuple[int, ...]] = {}
    for p, j in joint.items():
        pname = body.names[p]
        if pname in m.ends:
            e = m.ends[pname]
            if e == "":
                ends[p] = ()
                continue
            k = lookup.get(_norm_name(e))
            if k is None:
                raise InputError(f"{m.source}: parts.{pname}.end: no joint {e!r} in {bvh.source}")
            ends[p] = (k,)
            continue
        below = {joint[q] for q in joint if q != p and p in body.ancestors[q]}
        ends[p] = _auto_end(bvh, j, below)
    return _Mapping(joint, ends)


def _auto_end(bvh: Bvh, j: int, below: set[int]) -> tuple[int, ...]:
    """The joints joint j's rest bone points at (their mean): its children that
    lead to joints mapped to the part's descendants, else its only child or
    End Site (``(-1,)``); empty if there is no such direction."""
    jt = bvh.joints[j]
    leading = []
    for c in jt.children:
        stack = [c]
        while stack:
            node = stack.pop()
            if node in below:
                leading.append(c)
                break
            stack.extend(bvh.joints[node].children)
    if leading:
        return tuple(leading)
    if len(jt.children) == 1:
        return (jt.children[0],)
    return (-1,) if not jt.children and jt.end is not None else ()


def _shortest_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of least angle taking unit vector a onto unit vector b."""
    from .rotations import exp_so3

    v = np.cross(a, b)
    s = np.linalg.norm(v)
    c = float(a @ b)
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        return exp_so3(np.pi * perp / np.linalg.norm(perp))
    return exp_so3(v / s * np.arctan2(s, c))


def _our_bone(body: Body, p: int) -> np.ndarray:
    """Rest bone direction of part p: towards the mean of its children's joints,
    or for a leaf along its z axis towards its mesh."""
    kids = [k for k in range(len(body.parts)) if body.parent_index[k] == p]
    if kids:
        d = np.mean([body.parts[k].joint for k in kids], axis=0)
        if np.linalg.norm(d) > MIN_BONE:
            return d / np.linalg.norm(d)
    z = float(body.parts[p].vertices[:, 2].mean())
    return np.array([0.0, 0.0, 1.0 if z >= 0 else -1.0])


def _leg_scale(bvh: Bvh, mp: _Mapping, body: Body, rest: np.ndarray) -> float | None:
    """Metres per file unit from the right leg: hip-knee-ankle where the file's
    shin has a child joint (the ankle), else hip-knee; None if unmapped."""
    if "thigh_r" not in body.index or "shin_r" not in body.index:
        return None
    th, sh = mp.joint.get(body.index["thigh_r"]), mp.joint.get(body.index["shin_r"])
    if th is None or sh is None:
        return None
    shin = body.parts[body.index["shin_r"]]
    ours = float(np.linalg.norm(shin.joint))
    theirs = float(np.linalg.norm(rest[sh] - rest[th]))
    kids = bvh.joints[sh].children
    if kids:
        ank = shin.markers.get("ankle_r")
        ours += float(np.linalg.norm(ank)) if ank is not None else \
            -float(shin.vertices[:, 2].min()) - DEFAULT_ANKLE_HEIGHT
        theirs += float(np.linalg.norm(rest[kids[0]] - rest[sh]))
    return ours / theirs if theirs > MIN_BONE else None


def bvh_to_poses(bvh: Bvh, body: Body, bmap: BvhMap | None = None, fps: float | None = None,
                 ground: bool = True, centre: bool = True) -> list[Pose]:
    """The file's motion as body poses, resampled to ``fps`` (default: the file's rate).

    ``ground``: shift the clip vertically so that its lowest vertex over all
    frames touches the floor; ``centre``: move it so that the root starts
    above the origin. Returns one Pose per output frame, ``t = k / fps`` for
    every ``t`` within the file's duration.
    """
    m = bmap or BvhMap()
    mp = resolve_map(bvh, body, m)
    C = axes_matrix(m.up, m.forward)
    rest = rest_positions(bvh)
    scale = m.scale
    if scale is None:
        scale = _leg_scale(bvh, mp, body, rest)
        if scale is None:
            raise InputError(f"{bvh.source}: cannot scale the file to the body without both right-leg "
                             f"joints mapped (thigh_r, shin_r); give scale: in a --bvh-map")
    # rest alignment of each mapped part
    align = {}
    for p, j in mp.joint.items():
        e = mp.end.get(p, ())
        d = None
        if e == (-1,):
            d = bvh.joints[j].end
        elif e:
            d = np.mean([rest[c] - rest[j] for c in e], axis=0)
        align[p] = np.eye(3)
        if d is not None and np.linalg.norm(d) > MIN_BONE:
            ours, theirs = _our_bone(body, p), C @ d / np.linalg.norm(d)
            if np.degrees(np.arccos(np.clip(ours @ theirs, -1, 1))) > REST_SNAP_DEG:
                align[p] = _shortest_rotation(ours, theirs)
    G = global_transforms(bvh)
    F = len(G)
    Rg = np.einsum("ij,fkjl,ml->fkim", C, G[:, :, :3, :3], C)  # C G C^T
    Pg = np.einsum("ij,fkj->fki", C, G[:, :, :3, 3]) * scale
    P = len(body.parts)
    Rw = np.zeros((F, P, 3, 3))
    for p in range(P):
        if p in mp.joint:
            Rw[:, p] = Rg[:, mp.joint[p]] @ align[p]
        else:
            par = body.parent_index[p]
            Rw[:, p] = Rw[:, par] if par >= 0 else np.eye(3)
    # positions: the hip centre follows the file's hips (else the root its joint)
    T = np.zeros((F, P, 4, 4))
    T[:, :, :3, :3] = Rw
    T[:, :, 3, 3] = 1.0
    R_local = np.empty((F, P, 3, 3))
    for f in range(F):
        R_local[f] = pose_from_world(body, T[f]).R_local
    from .motions import fk_batch

    T0 = fk_batch(body, R_local, np.zeros((F, 3)))
    hips = [body.index.get(n) for n in ("thigh_r", "thigh_l")]
    if all(h is not None and h in mp.joint for h in hips):
        ours = np.mean([T0[:, h, :3, 3] for h in hips], axis=0)
        theirs = np.mean([Pg[:, mp.joint[h]] for h in hips], axis=0)
    else:
        root = int(np.flatnonzero(body.parent_index < 0)[0])
        ours = T0[:, root, :3, 3]
        theirs = Pg[:, mp.joint[root]]
    t_root = theirs - ours
    poses = [Pose(R_local[f], t_root[f]) for f in range(F)]
    if fps is not None and abs(fps * bvh.frame_time - 1.0) > SAME_RATE_TOL:
        poses = resample(poses, bvh.frame_time, 1.0 / fps)
    if centre:
        off = poses[0].t_root[:2].copy()
        poses = [Pose(p.R_local, p.t_root - np.array([off[0], off[1], 0.0])) for p in poses]
    if ground:
        from .motions import clearance

        dz = float(clearance(body, poses).min())
        poses = [Pose(p.R_local, p.t_root - np.array([0.0, 0.0, dz])) for p in poses]
    return poses


def resample(poses: list[Pose], dt_in: float, dt_out: float) -> list[Pose]:
    """Resample poses from one frame interval to another: slerp rotations, lerp the root."""
    from scipy.spatial.transform import Rotation, Slerp

    F = len(poses)
    t_in = np.arange(F) * dt_in
    n_out = int(np.floor(t_in[-1] / dt_out + SAME_RATE_TOL)) + 1
    t_out = np.minimum(np.arange(n_out) * dt_out, t_in[-1])
    if F == 1:
        return [poses[0].copy() for _ in range(n_out)]
    R = np.stack([p.R_local for p in poses])
    P = R.shape[1]
    out_R = np.empty((n_out, P, 3, 3))
    for j in range(P):
        out_R[:, j] = Slerp(t_in, Rotation.from_matrix(R[:, j]))(t_out).as_matrix()
    t = np.stack([p.t_root for p in poses])
    out_t = np.stack([np.interp(t_out, t_in, t[:, k]) for k in range(3)], axis=1)
    return [Pose(out_R[k], out_t[k]) for k in range(n_out)]


def bvh_motion(path: str | os.PathLike, map_path: str | os.PathLike | None = None):
    """A motion function ``(body, n_frames, fps, rng, **_) -> list[Pose]`` playing a BVH file.

    ``n_frames`` past the clip's end hold its last pose. The function's
    ``duration`` attribute is the clip's length in seconds.
    """
    bvh = load_bvh(path)
    bmap = load_bvh_map(map_path) if map_path is not None else BvhMap()

    def motion(body: Body, n_frames: int, fps: float, rng=None, **_) -> list[Pose]:
        poses = bvh_to_poses(bvh, body, bmap, fps=fps)
        if n_frames <= len(poses):
            return poses[:n_frames]
        return poses + [poses[-1].copy() for _ in range(n_frames - len(poses))]

    motion.duration = (bvh.n_frames - 1) * bvh.frame_time
    motion.source = os.fspath(path)
    return motion
