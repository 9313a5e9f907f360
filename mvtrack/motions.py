"""Built-in motions of the 12-part body (pure math, no I/O).

A motion is a function ``(body, n_frames, fps, rng, **options) -> list[Pose]``
(DESIGN.md). The built-in motions are *scripts*: keyed tracks in seconds that
a small procedural animation engine turns into poses at any frame rate:

- the root (abdomen): horizontal position, heading, pitch and roll (world);
- spine, head and pelvis angles, and the forearms' carrying angle and
  pronation, the shins' small knee rotations (part Euler angles, below);
- the arms by two-bone inverse kinematics on wrist targets and elbow
  directions given in the *chest* frame;
- the legs by two-bone inverse kinematics on ankle targets given in the world
  (or in the root's heading frame for a kicking leg), with a lift above the
  floor: a planted foot (lift 0) is placed so that its lowest vertex touches
  the floor exactly, and the root height follows from what the planted legs
  reach (a smoothed lower envelope), less a keyed crouch. So feet never pass
  through the floor, planted feet do not slide, and knees bend as needed.

The cartwheel (:func:`cartwheel`) keys its joints the same way but places the
root by rolling without slipping over the lowest vertex: hands carry the body
through its inverted phase.

Tracks are interpolated with monotone cubic (PCHIP) curves: no overshoot, so
the interpolated values stay within the keys (and the joint limits), and
every key at a local extremum has zero velocity.

Part Euler angles ``(rx, ry, rz)`` in degrees (rotations about the part's own
axes): the root's rotation is ``Rz(rz) Ry(ry) Rx(rx)`` (heading, pitch forward,
roll to the right), every other part's local rotation is ``Ry(ry) Rx(rx)
Rz(rz)`` (flexion, abduction, twist about the bone). At rest the body faces
+x with its left towards +y, so for a limb hanging along -z: ``ry < 0`` swings
it forward (shoulder/hip flexion), ``ry > 0`` on a shin bends the knee,
``ry < 0`` on a forearm bends the elbow, ``rx < 0`` moves a right limb
outwards (abduction). :data:`JOINT_LIMITS_DEG` gives human ranges in this
convention; :func:`limit_violations` checks a pose sequence against them.

Randomness: every motion takes a seeded ``rng``; it warps the timing by a few
per cent and jitters the keys by a few degrees / centimetres, so seeds give
different but similar performances; the same seed gives the same poses.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .body import Body
from .errors import InputError
from .kinematics import Pose, rest_pose

# ---------------------------------------------------------------------------
# constants

#: The 12 parts the built-in motions drive (the paper's model).
PART_NAMES = ("abdomen", "chest", "head", "upper_arm_r", "forearm_r", "upper_arm_l",
              "forearm_l", "waist", "thigh_r", "shin_r", "thigh_l", "shin_l")
#: Euler order of the root ("zyx": heading, pitch, roll) and of the joints
#: ("yxz": flexion, abduction, twist), as scipy intrinsic sequences of the
#: angles (rz, ry, rx) and (ry, rx, rz).
ROOT_EULER = "ZYX"
JOINT_EULER = "YXZ"
#: Knee flexion (deg) of a planted leg at full reach when the root height is
#: set from the feet (a standing leg is never locked straight).
STANCE_KNEE_DEG = 8.0
#: Lower-envelope filter of the root height: window and Gaussian smoothing (s).
HEIGHT_WINDOW_S = 0.16
HEIGHT_SMOOTH_S = 0.05
#: Fixed-point iterations of root height, foot contact and IK corrections.
IK_ITERATIONS = 8
#: Reach kept below a fully straight two-bone limb (fraction of L1 + L2).
REACH_MARGIN = 1e-4
#: Ankle height above the sole (m) where a shin has no ankle marker.
DEFAULT_ANKLE_HEIGHT = 0.06
#: Largest IK target correction (m) for the lower parts' extra rotations.
MAX_IK_OFFSET = 0.08
#: A foot key with lift below this (m) is planted (on the floor).
PLANTED_LIFT = 1e-4
#: Default key jitter of the built-in motions: degrees, metres, timing warp (fraction).
JITTER_DEG = 2.0
JITTER_M = 0.01
JITTER_TIME = 0.04
#: Spacing (s) of the knots of the smooth random key offsets.
JITTER_KNOT_S = 0.6

#: Human joint ranges (deg) as ((rx lo, hi), (ry lo, hi), (rz lo, hi)) in the
#: Euler convention above, for the spine, neck, pelvis, elbows and knees.
#: Right-side values; the left side mirrors rx and rz.
JOINT_LIMITS_DEG: dict[str, tuple[tuple[float, float], ...]] = {
    "chest": ((-35.0, 35.0), (-30.0, 60.0), (-45.0, 45.0)),
    "head": ((-40.0, 40.0), (-50.0, 70.0), (-80.0, 80.0)),
    "waist": ((-25.0, 25.0), (-30.0, 30.0), (-35.0, 35.0)),
    # elbow: flexion 0..150, carrying angle / laxity, pronation-supination
    "forearm_r": ((-20.0, 10.0), (-150.0, 5.0), (-90.0, 90.0)),
    # knee: flexion 0..150, small varus/valgus, tibial rotation
    "shin_r": ((-6.0, 6.0), (-5.0, 150.0), (-30.0, 30.0)),
}
#: Ball joints (shoulder, hip), right side: ranges (deg) of the bone
#: direction ``d`` in the parent frame, as flexion (forward swing in the
#: sagittal plane, ``atan2(d_x, -d_z)``; legs only, meaningless for a raised
#: arm), extension (behind the frontal plane, ``asin(-d_x)``), abduction
#: (``asin`` of the outward component; negative: across the body), and of the
#: twist about the bone relative to the shortest swing from rest (for the
#: shoulder, negative is external rotation: a pitcher's lay-back reaches
#: 150-170 degrees).
BALL_LIMITS_DEG: dict[str, dict[str, tuple[float, float]]] = {
    "upper_arm_r": {"extension": (-90.0, 65.0), "abduction": (-50.0, 90.0), "twist": (-170.0, 120.0)},
    "thigh_r": {"flexion": (-40.0, 130.0), "extension": (-90.0, 40.0), "abduction": (-35.0, 75.0),
                "twist": (-50.0, 50.0)},
}


#: The flexion measure is checked only while the limb is abducted less than this (deg).
FLEXION_MAX_ABDUCTION_DEG = 45.0


def _mirror(lim):
    (a, b), ry, (c, d) = lim
    return ((-b, -a), ry, (-d, -c))


for _r in list(JOINT_LIMITS_DEG):
    JOINT_LIMITS_DEG[_r[:-1] + "l"] = _mirror(JOINT_LIMITS_DEG[_r])
for _r in list(BALL_LIMITS_DEG):
    _d = dict(BALL_LIMITS_DEG[_r])
    _d["twist"] = (-_d["twist"][1], -_d["twist"][0])
    BALL_LIMITS_DEG[_r[:-1] + "l"] = _d


# ---------------------------------------------------------------------------
# angles, batch kinematics


def angles_to_matrices(angles_deg: np.ndarray, root: bool = False) -> np.ndarray:
    """(..., 3) Euler angles (rx, ry, rz) in degrees -> (..., 3, 3) rotations.

    ``root``: ``Rz Ry Rx`` (heading, pitch, roll); else ``Ry Rx Rz``.
    """
    from scipy.spatial.transform import Rotation

    a = np.asarray(angles_deg, float)
    shape = a.shape[:-1]
    a = a.reshape(-1, 3)
    if root:
        R = Rotation.from_euler(ROOT_EULER, a[:, [2, 1, 0]], degrees=True).as_matrix()
    else:
        R = Rotation.from_euler(JOINT_EULER, a[:, [1, 0, 2]], degrees=True).as_matrix()
    return R.reshape(shape + (3, 3))


def matrices_to_angles(R: np.ndarray, root: bool = False) -> np.ndarray:
    """Inverse of :func:`angles_to_matrices`: (..., 3, 3) -> (..., 3) degrees (rx, ry, rz)."""
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, float)
    shape = R.shape[:-2]
    rot = Rotation.from_matrix(R.reshape(-1, 3, 3))
    if root:
        e = rot.as_euler(ROOT_EULER, degrees=True)[:, [2, 1, 0]]
    else:
        e = rot.as_euler(JOINT_EULER, degrees=True)[:, [1, 0, 2]]
    return e.reshape(shape + (3,))


def joint_angles(body: Body, poses: list[Pose]) -> np.ndarray:
    """(F, P, 3) Euler angles (deg, rx ry rz) of every part's local rotation.

    The root in its convention (heading, pitch, roll), the others in theirs.
    """
    R = np.stack([p.R_local for p in poses])
    out = matrices_to_angles(R)
    root = np.flatnonzero(body.parent_index < 0)
    out[:, root] = matrices_to_angles(R[:, root], root=True)
    return out


def fk_batch(body: Body, R_local: np.ndarray, t_root: np.ndarray) -> np.ndarray:
    """Forward kinematics of many frames: (F, P, 3, 3), (F, 3) -> (F, P, 4, 4) ``T_world_part``."""
    F, P = R_local.shape[:2]
    T = np.zeros((F, P, 4, 4))
    T[:, :, 3, 3] = 1.0
    par = body.parent_index
    off = body.joint_offsets
    for j in range(P):
        if par[j] < 0:
            T[:, j, :3, :3] = R_local[:, j]
            T[:, j, :3, 3] = t_root
        else:
            Rp = T[:, par[j], :3, :3]
            T[:, j, :3, :3] = Rp @ R_local[:, j]
            T[:, j, :3, 3] = Rp @ off[j] + T[:, par[j], :3, 3]
    return T


def poses_to_arrays(poses: list[Pose]) -> tuple[np.ndarray, np.ndarray]:
    """list of Pose -> (F, P, 3, 3) R_local, (F, 3) t_root."""
    return np.stack([p.R_local for p in poses]), np.stack([p.t_root for p in poses])


def arrays_to_poses(R_local: np.ndarray, t_root: np.ndarray) -> list[Pose]:
    return [Pose(np.array(R_local[f]), np.array(t_root[f])) for f in range(len(R_local))]


def world_vertices(body: Body, T_world_part: np.ndarray, parts=None) -> np.ndarray:
    """(F, P, 4, 4) poses -> (F, V, 3) world vertices of ``parts`` (default all)."""
    idx = range(len(body.parts)) if parts is None else parts
    out = []
    for j in idx:
        v = body.parts[j].vertices
        out.append(np.einsum("fij,vj->fvi", T_world_part[:, j, :3, :3], v) + T_world_part[:, j, None, :3, 3])
    return np.concatenate(out, axis=1)


# ---------------------------------------------------------------------------
# joint limits


def _ball_measures(R_local: np.ndarray, side: float) -> np.ndarray:
    """(F, 3, 3) local rotations of a limb hanging along -z -> dict of (F,) degrees
    (flexion, extension, abduction, twist); ``side`` -1 for a right limb, +1 for a left one."""
    d = -R_local[:, :, 2]
    flex = np.degrees(np.arctan2(d[:, 0], -d[:, 2]))
    ext = np.degrees(np.arcsin(np.clip(-d[:, 0], -1.0, 1.0)))
    abd = np.degrees(np.arcsin(np.clip(side * d[:, 1], -1.0, 1.0)))
    return {"flexion": flex, "extension": ext, "abduction": abd, "twist": limb_twist(R_local)}


def limb_twist(R_local: np.ndarray) -> np.ndarray:
    """(F, 3, 3) rotations of a limb hanging along -z at rest -> (F,) twist (deg).

    The rotation about the bone that is left after the shortest swing taking
    the rest direction -z to the bone's direction (swing-twist split);
    undefined only for a bone pointing straight up.
    """
    R_local = np.asarray(R_local, float)
    d = -R_local[:, :, 2]
    rest = np.array([0.0, 0.0, -1.0])
    axis = np.cross(rest, d)
    s = np.linalg.norm(axis, axis=1)
    c = d @ rest
    k = axis / np.maximum(s, 1e-12)[:, None]
    K = np.zeros((len(d), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 0] = -k[:, 2], k[:, 1], k[:, 2]
    K[:, 1, 2], K[:, 2, 0], K[:, 2, 1] = -k[:, 0], -k[:, 1], k[:, 0]
    S = np.eye(3) + s[:, None, None] * K + (1 - c)[:, None, None] * (K @ K)
    S[s < 1e-9] = np.where((c[s < 1e-9] > 0)[:, None, None], np.eye(3), np.diag([1.0, -1.0, -1.0]))
    Tw = np.transpose(S, (0, 2, 1)) @ R_local  # a rotation about z
    return np.degrees(np.arctan2(Tw[:, 1, 0], Tw[:, 0, 0]))


def limit_violations(body: Body, poses: list[Pose], tol_deg: float = 0.5) -> list[tuple[str, str, int, float]]:
    """Joint-limit violations of a pose sequence: list of (part, measure, frame, value deg)."""
    out = []
    R = np.stack([p.R_local for p in poses])
    for name, lim in JOINT_LIMITS_DEG.items():
        if name not in body.index:
            continue
        ang = matrices_to_angles(R[:, body.index[name]])
        for k, axis in enumerate(("rx", "ry", "rz")):
            lo, hi = lim[k]
            bad = np.flatnonzero((ang[:, k] < lo - tol_deg) | (ang[:, k] > hi + tol_deg))
            if len(bad):
                f = int(bad[np.argmax(np.abs(ang[bad, k]))])
                out.append((name, axis, f, float(ang[f, k])))
    for name, lim in BALL_LIMITS_DEG.items():
        if name not in body.index:
            continue
        side = -1.0 if name.endswith("_r") else 1.0
        m = _ball_measures(R[:, body.index[name]], side)
        for key, (lo, hi) in lim.items():
            v = m[key]
            out_of = (v < lo - tol_deg) | (v > hi + tol_deg)
            if key == "flexion":  # defined in the sagittal plane only
                out_of &= np.abs(m["abduction"]) < FLEXION_MAX_ABDUCTION_DEG
            bad = np.flatnonzero(out_of)
            if len(bad):
                f = int(bad[np.argmax(np.abs(v[bad]))])
                out.append((name, key, f, float(v[f])))
    return out


# ---------------------------------------------------------------------------
# curves and inverse kinematics


def curve(times: np.ndarray, values: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """Monotone cubic (PCHIP) curve through keys, held constant outside them.

    ``times`` (K,) increasing, ``values`` (K, D) -> function (N,) -> (N, D).
    """
    from scipy.interpolate import PchipInterpolator

    times = np.asarray(times, float)
    values = np.asarray(values, float).reshape(len(times), -1)
    if len(times) == 1:
        return lambda t: np.repeat(values, len(np.atleast_1d(t)), axis=0)
    f = PchipInterpolator(times, values, axis=0, extrapolate=False)

    def ev(t):
        return f(np.clip(np.atleast_1d(np.asarray(t, float)), times[0], times[-1]))

    return ev


def _normalize(v: np.ndarray, fallback: np.ndarray | None = None) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    out = v / np.maximum(n, 1e-12)
    if fallback is not None:
        out = np.where(n > 1e-9, out, fallback)
    return out


def two_bone_ik(joint: np.ndarray, target: np.ndarray, pole: np.ndarray, L1: float, L2: float,
                bend: float) -> tuple[np.ndarray, np.ndarray]:
    """Two-bone inverse kinematics of a limb hanging along its -z axis.

    The upper bone runs from ``joint`` to the middle joint at ``(0, 0, -L1)``
    of its frame, the lower bone from there to the end at ``(0, 0, -L2)`` of
    the lower frame, the hinge is the lower part's y axis. The middle joint is
    placed on the side of the shoulder-target line towards ``pole``.

    Args:
        joint, target, pole: (N, 3) in one frame (the parent's, or world).
        bend: +1 for a knee (the lower bone folds backwards, towards -x of
            the upper frame; the knee points at the pole), -1 for an elbow
            (the lower bone folds forwards; the elbow points at the pole).

    Returns:
        R_upper (N, 3, 3) in the frame of the inputs, and the hinge angle
        (N,) rad: the lower part's local rotation is ``Ry(hinge)``.
    """
    d_vec = target - joint
    dist = np.linalg.norm(d_vec, axis=1)
    u = _normalize(d_vec, np.array([0.0, 0.0, -1.0]))
    d = np.clip(dist, abs(L1 - L2) + 1e-6, (L1 + L2) * (1 - REACH_MARGIN))
    cos_a = np.clip((L1 ** 2 + d ** 2 - L2 ** 2) / (2 * L1 * d), -1.0, 1.0)
    sin_a = np.sqrt(1 - cos_a ** 2)
    w = pole - np.sum(pole * u, axis=1, keepdims=True) * u
    alt = np.cross(u, np.array([0.0, 1.0, 0.0]))
    w = _normalize(w, _normalize(alt, np.array([1.0, 0.0, 0.0])))
    mid = joint + L1 * (cos_a[:, None] * u + sin_a[:, None] * w)
    z_up = (joint - mid) / L1
    xp = w - np.sum(w * z_up, axis=1, keepdims=True) * z_up
    x_up = bend * _normalize(xp, np.array([1.0, 0.0, 0.0]))
    y_up = np.cross(z_up, x_up)
    R = np.stack([x_up, y_up, z_up], axis=2)
    cos_b = np.clip((L1 ** 2 + L2 ** 2 - d ** 2) / (2 * L1 * L2), -1.0, 1.0)
    knee = np.pi - np.arccos(cos_b)
    return R, bend * knee


def _rz(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    R[..., 0, 0] = c
    R[..., 0, 1] = -s
    R[..., 1, 0] = s
    R[..., 1, 1] = c
    R[..., 2, 2] = 1.0
    return R


# ---------------------------------------------------------------------------
# the script


@dataclass
class Script:
    """Keyed tracks of one performance (times in seconds).

    Rows are tuples, ``t`` first:

    - ``root``: (t, x, y, heading, pitch, roll) world metres and degrees.
    - ``crouch``: (t, metres) lowering of the root below what the feet reach.
    - ``joints``: part -> (t, rx, ry, rz) degrees (spine, head, waist; for a
      forearm or shin only rx and rz are used: the hinge comes from the IK).
    - ``arms``: "r"/"l" -> (t, wrist x, y, z, elbow pole x, y, z) chest frame.

    - ``legs``: "r"/"l" -> (t, ankle x, y, lift, foot heading deg, knee
      pole elevation deg) in ``leg_frames[side]`` ("world" or "heading":
      relative to the root's horizontal position and heading).
    """

    duration: float
    root: list
    crouch: list = field(default_factory=lambda: [(0.0, 0.0)])
    joints: dict = field(default_factory=dict)
    arms: dict = field(default_factory=dict)
    legs: dict = field(default_factory=dict)
    leg_frames: dict = field(default_factory=dict)


def _arr(rows) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(rows, float)
    return a[:, 0], a[:, 1:]


@dataclass(frozen=True)
class _Limb:
    upper: int
    lower: int
    L1: float
    L2: float
    end: np.ndarray  # (3,) end point in the lower frame


def _limb(body: Body, upper: str, lower: str, marker: str | None, fallback_len: float) -> _Limb:
    iu, il = body.index[upper], body.index[lower]
    off = body.parts[il].joint
    if abs(off[0]) > 1e-6 or abs(off[1]) > 1e-6 or off[2] >= 0:
        raise InputError(f"body: part {lower!r} must hang below {upper!r} along -z for the built-in motions")
    L1 = float(-off[2])
    mk = body.parts[il].markers.get(marker) if marker else None
    end = np.array(mk, float) if mk is not None else np.array([0.0, 0.0, -fallback_len])
    return _Limb(iu, il, L1, float(np.linalg.norm(end)), end)


def _require(body: Body, motion: str) -> None:
    missing = [n for n in PART_NAMES if n not in body.index]
    if missing:
        raise InputError(f"motion {motion}: the body lacks part(s) {', '.join(missing)} "
                         f"(built-in motions drive the 12-part model)")


def _check_sampling(body: Body, motion: str, n_frames: int, fps: float, speed: float) -> None:
    """The body drives ``motion`` (:func:`_require`) and the sampling is valid."""
    _require(body, motion)
    if n_frames < 1:
        raise InputError(f"motion: expected at least 1 frame, got {n_frames}")
    if not fps > 0 or not speed > 0:
        raise InputError(f"motion: fps and speed must be positive, got fps={fps}, speed={speed}")


def _ankle_len(body: Body, shin: str, marker: str) -> float:
    mk = body.parts[body.index[shin]].markers.get(marker)
    if mk is not None:
        return float(np.linalg.norm(mk))
    zmin = float(body.parts[body.index[shin]].vertices[:, 2].min())
    return -zmin - DEFAULT_ANKLE_HEIGHT


def _time_warp(rng: np.random.Generator | None, duration: float, amount: float):
    """A smooth monotone map of script time (keys) with random local tempo."""
    if rng is None or amount <= 0:
        return lambda t: np.asarray(t, float)
    n = 6
    knots = np.linspace(0, duration, n + 1)
    rates = np.clip(1.0 + amount * rng.standard_normal(n), 0.8, 1.25)
    warped = np.concatenate([[0.0], np.cumsum(rates * np.diff(knots))])
    return lambda t: np.interp(np.asarray(t, float), knots, warped)


def _smooth_noise(rng: np.random.Generator, duration: float, n_cols: int, sigma: np.ndarray):
    """A smooth random offset (N,) -> (N, n_cols): PCHIP through Gaussian knots.

    Knots every :data:`JITTER_KNOT_S` seconds; ``sigma`` (n_cols,) their
    standard deviations (zero columns stay zero).
    """
    n = max(2, int(np.ceil(duration / JITTER_KNOT_S)) + 2)
    knots = np.linspace(-JITTER_KNOT_S, duration + JITTER_KNOT_S, n)
    vals = rng.standard_normal((n, n_cols)) * sigma
    return curve(knots, vals)


def _update_offset(offset: np.ndarray, error: np.ndarray, reach_vec: np.ndarray, limb: _Limb) -> np.ndarray:
    """IK target correction for the lower part's extra rotations (carrying angle, varus).

    Updated only where the target is within reach; bounded by
    :data:`MAX_IK_OFFSET` so that an unreachable target cannot run away.
    """
    reachable = np.linalg.norm(reach_vec, axis=1) < (limb.L1 + limb.L2) * (1 - 10 * REACH_MARGIN)
    new = offset + np.where(reachable[:, None], error, 0.0)
    n = np.linalg.norm(new, axis=1, keepdims=True)
    return new * np.minimum(1.0, MAX_IK_OFFSET / np.maximum(n, 1e-12))


def _smooth_lower_envelope(z: np.ndarray, dt: float) -> np.ndarray:
    from scipy.ndimage import gaussian_filter1d, minimum_filter1d

    if len(z) < 3:
        return z
    w = max(1, int(round(HEIGHT_WINDOW_S / dt)))
    s = max(HEIGHT_SMOOTH_S / dt, 1e-3)
    env = gaussian_filter1d(minimum_filter1d(z, size=2 * w + 1, mode="nearest"), s, mode="nearest")
    return np.minimum(env, z)


def realise(body: Body, script: Script, n_frames: int, fps: float, rng: np.random.Generator | None = None,
            speed: float = 1.0, jitter: float = 1.0) -> list[Pose]:
    """Turn a :class:`Script` into ``n_frames`` poses sampled at ``fps``.

    ``speed`` scales the tempo (2 = twice as fast); frames past the end of
    the script hold its last pose. ``jitter`` scales the random variation.
    """
    _check_sampling(body, "script", n_frames, fps, speed)
    idx = body.index
    P = len(body.parts)
    F = int(n_frames)
    dt = speed / fps
    warp = _time_warp(rng if jitter > 0 else None, script.duration, JITTER_TIME * jitter)
    t = np.minimum(np.arange(F) * dt, script.duration)

    def track(rows, cols_deg=(), cols_m=()):
        a = np.asarray(rows, float)
        v = curve(warp(a[:, 0]), a[:, 1:])(t)
        if rng is not None and jitter > 0 and (cols_deg or cols_m):
            sig = np.zeros(v.shape[1])
            sig[[c - 1 for c in cols_deg]] = JITTER_DEG * jitter
            sig[[c - 1 for c in cols_m]] = JITTER_M * jitter
            v = v + _smooth_noise(rng, script.duration, v.shape[1], sig)(t)
        return v

    root = track(script.root, cols_deg=(3, 4, 5), cols_m=(1, 2))
    R = np.tile(np.eye(3), (F, P, 1, 1))
    r0 = idx["abdomen"]
    R[:, r0] = angles_to_matrices(np.stack([root[:, 4], root[:, 3], root[:, 2]], 1), root=True)
    extra = {}
    for name, rows in script.joints.items():
        ang = track(rows, cols_deg=(1, 2, 3))
        lim = JOINT_LIMITS_DEG.get(name)
        if lim is not None:
            ang = np.clip(ang, [l[0] for l in lim], [l[1] for l in lim])
        if name.startswith(("forearm", "shin")):
            extra[name] = ang
        else:
            R[:, idx[name]] = angles_to_matrices(ang)

    # arms: IK in the chest frame
    for side in ("r", "l"):
        if side not in script.arms:
            continue
        limb = _limb(body, f"upper_arm_{side}", f"forearm_{side}", f"wrist_{side}", 0.25)
        a = track(script.arms[side], cols_m=(1, 2, 3))
        wrist, pole = a[:, :3], a[:, 3:]
        shoulder = np.tile(body.parts[limb.upper].joint, (F, 1))
        ex = extra.get(f"forearm_{side}", np.zeros((F, 3)))
        offset = np.zeros((F, 3))
        for _ in range(IK_ITERATIONS):
            Ru, hinge = two_bone_ik(shoulder, wrist + offset, pole, limb.L1, limb.L2, bend=-1.0)
            Rl = angles_to_matrices(np.stack([ex[:, 0], np.degrees(hinge), ex[:, 2]], 1))
            got = shoulder + Ru @ np.array([0, 0, -limb.L1]) + np.einsum("fij,j->fi", Ru @ Rl, limb.end)
            offset = _update_offset(offset, wrist - got, wrist - shoulder, limb)
        R[:, limb.upper], R[:, limb.lower] = Ru, Rl

    # legs: IK in world, root height from the planted feet
    legs = {}
    for side in ("r", "l"):
        if side not in script.legs:
            continue
        limb = _limb(body, f"thigh_{side}", f"shin_{side}", f"ankle_{side}",
                     _ankle_len(body, f"shin_{side}", f"ankle_{side}"))
        a = track(script.legs[side])  # no jitter: planted feet must not slide
        legs[side] = (limb, a)
    crouch = track(script.crouch)[:, 0]
    root_z0 = float(body.parts[r0].joint[2])
    t_root = np.stack([root[:, 0], root[:, 1], np.full(F, root_z0)], 1)
    waist = idx["waist"]
    contact = {s: np.full(F, DEFAULT_ANKLE_HEIGHT) for s in legs}  # ankle height when touching
    offsets = {}
    heading = np.radians(root[:, 2])
    n_iter = IK_ITERATIONS
    for it in range(n_iter + 1):
        T = fk_batch(body, R, t_root)
        # targets in world
        targets, planted, poles = {}, {}, {}
        for s, (limb, a) in legs.items():
            xy, lift, fh, pe = a[:, 0:2], a[:, 2], np.radians(a[:, 3]), np.radians(a[:, 4])
            if script.leg_frames.get(s, "world") == "heading":
                c, sn = np.cos(heading), np.sin(heading)
                xy = t_root[:, :2] + np.stack([c * xy[:, 0] - sn * xy[:, 1], sn * xy[:, 0] + c * xy[:, 1]], 1)
                fh = fh + heading
            targets[s] = np.concatenate([xy, (contact[s] + lift)[:, None]], 1)
            planted[s] = lift < PLANTED_LIFT
            poles[s] = np.stack([np.cos(pe) * np.cos(fh), np.cos(pe) * np.sin(fh), np.sin(pe)], 1)
        # root height: what the planted legs reach, less the crouch
        if legs:
            zmax = np.full(F, np.inf)
            for s, (limb, a) in legs.items():
                hip0 = T[:, waist, :3, :3] @ body.parts[limb.upper].joint + T[:, waist, :3, 3]
                hip0[:, 2] -= t_root[:, 2]
                k = np.radians(STANCE_KNEE_DEG)
                Lr = np.sqrt(limb.L1 ** 2 + limb.L2 ** 2 + 2 * limb.L1 * limb.L2 * np.cos(k))
                horiz = np.linalg.norm(targets[s][:, :2] - hip0[:, :2], axis=1)
                reach = np.sqrt(np.maximum(Lr ** 2 - horiz ** 2, 0.0))
                z = targets[s][:, 2] - hip0[:, 2] + reach
                zmax = np.where(planted[s], np.minimum(zmax, z), zmax)
            ok = np.isfinite(zmax)
            if not ok.any():
                zmax = np.full(F, root_z0)
            elif not ok.all():
                zmax = np.interp(np.arange(F), np.flatnonzero(ok), zmax[ok])
            t_root[:, 2] = _smooth_lower_envelope(zmax, dt) - crouch
            T = fk_batch(body, R, t_root)
        # solve the legs
        for s, (limb, a) in legs.items():
            Rw = T[:, waist, :3, :3]
            hip = Rw @ body.parts[limb.upper].joint + T[:, waist, :3, 3]
            off = offsets.get(s, np.zeros((F, 3)))
            Ru_w, hinge = two_bone_ik(hip, targets[s] + off, poles[s], limb.L1, limb.L2, bend=1.0)
            ex = extra.get(f"shin_{s}", np.zeros((F, 3)))
            Rl = angles_to_matrices(np.stack([ex[:, 0], np.degrees(hinge), ex[:, 2]], 1))
            R[:, limb.upper] = np.transpose(Rw, (0, 2, 1)) @ Ru_w
            R[:, limb.lower] = Rl
            got = hip + Ru_w @ np.array([0, 0, -limb.L1]) + np.einsum("fij,j->fi", Ru_w @ Rl, limb.end)
            offsets[s] = _update_offset(off, targets[s] - got, targets[s] - hip, limb)
        if it < n_iter:
            # the ankle height at which each foot's lowest vertex touches the floor
            T = fk_batch(body, R, t_root)
            for s, (limb, a) in legs.items():
                ankle = np.einsum("fij,j->fi", T[:, limb.lower, :3, :3], limb.end) + T[:, limb.lower, :3, 3]
                vz = world_vertices(body, T, [limb.lower])[:, :, 2].min(axis=1)
                contact[s] = ankle[:, 2] - vz
    # the contact iteration converges to a few millimetres where a bent
    # standing leg is ill-conditioned (no ankle joint): lift what is left
    T = fk_batch(body, R, t_root)
    t_root[:, 2] -= np.minimum(world_vertices(body, T)[:, :, 2].min(axis=1), 0.0)
    return arrays_to_poses(R, t_root)


# ---------------------------------------------------------------------------
# built-in scripts


def _arm_lift_target(body: Body, target) -> float:
    """Shoulder flexion (deg, negative) pointing the right arm at ``target`` in the sagittal plane."""
    sh = body.parts[body.index["upper_arm_r"]]
    ch = body.parts[body.index["chest"]]
    ab = body.parts[body.index["abdomen"]]
    p = ab.joint + ch.joint + sh.joint
    d = np.asarray(target, float) - p
    return -float(np.degrees(np.arctan2(d[0], -d[2])))


def arm_lift_body(body: Body) -> Body:
    """The paper's section 3.2 model: only the right arm moves, one axis per joint.

    Every part is frozen except ``upper_arm_r`` and ``forearm_r``, each
    rotating about its y axis (the axis across the body): 2 parameters.
    """
    _require(body, "arm_lift")
    dofs = {p.name: () for p in body.parts}
    dofs["upper_arm_r"] = ("ry",)
    dofs["forearm_r"] = ("ry",)
    return body.with_dofs(dofs)


#: Arm lift timing (s): rest, lift, hold.
ARM_LIFT_TIMES = (0.3, 2.3, 3.0)
#: Peak elbow flexion (deg, negative) half-way through the lift.
ARM_LIFT_ELBOW_DEG = -35.0


def arm_lift(body: Body, n_frames: int, fps: float, rng: np.random.Generator | None = None, *,
             speed: float = 1.0, target=(4.0, 0.0, 1.5), **_) -> list[Pose]:
    """The right arm lifts from hanging to pointing at ``target`` (camera 1), paper 3.2.

    Only ``upper_arm_r`` and ``forearm_r`` rotate, each about its y axis, so
    the motion is representable by :func:`arm_lift_body`'s 2 parameters;
    the rest of the body stays at rest. The elbow bends on the way up and
    straightens at the end. Deterministic (``rng`` unused: the paper's
    experiment is one fixed motion).
    """
    _require(body, "arm_lift")
    t0, t1, t2 = ARM_LIFT_TIMES
    flex = _arm_lift_target(body, target)
    sh = curve([0, t0, t1, t2], [[0.0], [0.0], [flex], [flex]])
    el = curve([0, t0, (t0 + t1) / 2, t1, t2], [[0.0], [0.0], [ARM_LIFT_ELBOW_DEG], [0.0], [0.0]])
    t = np.minimum(np.arange(int(n_frames)) * speed / fps, t2)
    base = rest_pose(body)
    iu, il = body.index["upper_arm_r"], body.index["forearm_r"]
    out = []
    a_sh, a_el = sh(t)[:, 0], el(t)[:, 0]
    Ru = angles_to_matrices(np.stack([np.zeros_like(t), a_sh, np.zeros_like(t)], 1))
    Rl = angles_to_matrices(np.stack([np.zeros_like(t), a_el, np.zeros_like(t)], 1))
    for f in range(len(t)):
        p = base.copy()
        p.R_local[iu] = Ru[f]
        p.R_local[il] = Rl[f]
        out.append(p)
    return out


#: Rest arms: wrist beside the thigh, elbows slightly bent and pointing back.
ARM_REST_R = (0.04, -0.21, -0.24, -1.0, -0.2, 0.0)
ARM_REST_L = (0.04, 0.21, -0.24, -1.0, 0.2, 0.0)


PITCH_DURATION = 3.0


def pitch_script() -> Script:
    """A right-handed baseball pitch towards +x (paper 3.3: all 39 parameters).

    Set position side-on (facing -y), leg lift and coil, stride towards the
    target, foot strike, hips then shoulders rotate (hip-shoulder
    separation), the arm lays back (external rotation) and whips through
    release (wrist ~15 m/s), follow-through across the body with the back leg
    swinging round, recovery into a fielding stance facing the target.
    """
    root = [  # t, x, y, heading, pitch, roll
        (0.00, 0.00, 0.00, -90, 5, 0), (0.35, 0.00, 0.00, -90, 5, 0),
        (0.90, -0.06, 0.00, -105, 0, 4), (1.15, -0.02, 0.00, -100, -3, 6),
        (1.45, 0.38, 0.02, -80, 6, -5), (1.60, 0.52, 0.03, -45, 10, -12),
        (1.70, 0.62, 0.02, -8, 15, -16), (1.90, 0.72, -0.03, 12, 25, -8),
        (2.25, 0.82, -0.10, 8, 18, 0), (2.60, 0.85, -0.13, 4, 10, 0), (3.00, 0.85, -0.13, 4, 8, 0)]
    crouch = [(0.0, 0.03), (0.35, 0.03), (0.9, 0.02), (1.15, 0.07), (1.45, 0.06), (1.7, 0.05),
              (1.9, 0.05), (2.25, 0.05), (2.6, 0.07), (3.0, 0.07)]
    joints = {
        "chest": [(0.0, 0, 5, 0), (0.35, 0, 5, 0), (0.9, -3, 0, -10), (1.15, -5, -5, -15),
                  (1.45, -8, 0, -25), (1.6, -12, 8, -10), (1.7, -15, 20, 15), (1.9, -5, 35, 25),
                  (2.25, 0, 20, 10), (2.6, 0, 10, 0), (3.0, 0, 8, 0)],
        "waist": [(0.0, 0, 0, 0), (0.35, 0, 0, 0), (0.9, 3, -5, -8), (1.45, -4, 3, 12),
                  (1.6, -6, 5, 15), (1.7, -5, 8, 5), (1.9, 0, 10, -5), (2.6, 0, 3, 0), (3.0, 0, 3, 0)],
        "head": [(0.0, 0, 0, 70), (0.35, 0, 0, 70), (0.9, 5, 0, 75), (1.15, 5, 3, 75), (1.45, 8, -5, 72),
                 (1.6, 6, -10, 50), (1.7, 8, -15, -10), (1.9, 3, -25, -35), (2.25, 0, -10, -15),
                 (2.6, 0, -5, -5), (3.0, 0, -5, -5)],
        "forearm_r": [(0.0, -8, 0, 20), (0.35, -8, 0, 20), (1.45, -12, 0, -30), (1.7, -4, 0, 40),
                      (1.9, -6, 0, 70), (2.6, -8, 0, 20), (3.0, -8, 0, 20)],
        "forearm_l": [(0.0, 8, 0, -20), (0.35, 8, 0, -20), (1.45, 12, 0, 10), (1.7, 5, 0, -40),
                      (2.6, 8, 0, -20), (3.0, 8, 0, -20)],
        "shin_r": [(0.0, 0, 0, 0), (0.35, 0, 0, 0), (1.45, 3, 0, -8), (1.7, -3, 0, 10), (2.25, 2, 0, 0),
                   (3.0, 0, 0, 0)],
        "shin_l": [(0.0, 0, 0, 0), (0.35, 0, 0, 0), (1.45, -3, 0, 6), (1.7, 3, 0, -8), (3.0, 1, 0, 0)],
    }
    arms = {
        "r": [(0.00, 0.26, -0.03, 0.05, -0.3, -1, -0.6), (0.35, 0.26, -0.03, 0.05, -0.3, -1, -0.6),
              (0.90, 0.25, -0.02, 0.18, -0.3, -1, -0.7), (1.15, 0.22, -0.05, 0.12, -0.3, -1, -0.7),
              # take-away, then the forearm turns up and back about the elbow held
              # out at shoulder height (external rotation), poles at the elbow
              (1.32, 0.006, -0.364, -0.073, -0.23, -0.88, -0.42), (1.40, 0.179, -0.509, 0.205, -0.15, -0.97, -0.2),
              (1.47, 0.02, -0.523, 0.467, -0.1, -0.98, -0.15), (1.60, -0.152, -0.501, 0.441, -0.05, -0.99, -0.12),
              (1.65, 0.084, -0.498, 0.487, 0.2, -0.97, -0.1), (1.70, 0.40, -0.30, 0.48, -0.2, -1, -0.4),
              (1.80, 0.45, -0.05, 0.05, 0.0, -1, 0.0), (1.90, 0.25, -0.02, -0.12, -0.5, -1, 0.0),
              (2.25, 0.18, -0.12, -0.05, -1, -0.5, -0.2), (2.60, 0.30, -0.10, -0.05, -1, -0.6, -0.5),
              (3.00, 0.30, -0.10, -0.05, -1, -0.6, -0.5)],
        "l": [(0.00, 0.26, 0.05, 0.05, -0.3, 1, -0.6), (0.35, 0.26, 0.05, 0.05, -0.3, 1, -0.6),
              (0.90, 0.25, 0.04, 0.18, -0.3, 1, -0.6), (1.15, 0.25, 0.08, 0.15, -0.3, 1, -0.6),
              (1.30, 0.25, 0.40, 0.30, -0.3, 0.3, -1), (1.45, 0.20, 0.60, 0.30, 0.0, 0.3, -1),
              (1.60, 0.28, 0.45, 0.20, -0.5, 0.5, -1), (1.70, 0.18, 0.35, 0.05, -0.5, 1, -0.5),
              (1.90, 0.10, 0.32, -0.05, -0.5, 1, 0.0), (2.25, 0.20, 0.22, -0.05, -1, 0.5, -0.2),
              (2.60, 0.30, 0.12, -0.05, -1, 0.6, -0.5), (3.00, 0.30, 0.12, -0.05, -1, 0.6, -0.5)],
    }
    legs = {  # t, x, y, lift, heading, pole elevation
        "r": [(0.0, -0.12, 0.0, 0, -90, 0), (1.35, -0.12, 0.0, 0, -90, 0), (1.55, -0.12, 0.0, 0, -60, 0),
              (1.68, -0.12, 0.0, 0, -30, 0), (1.80, 0.05, -0.02, 0.12, -10, 10),
              (2.00, 0.45, -0.15, 0.25, 0, 20), (2.25, 0.95, -0.35, 0, 0, 0), (3.0, 0.95, -0.35, 0, 0, 0)],
        "l": [(0.0, 0.15, 0.0, 0, -90, 0), (0.35, 0.15, 0.0, 0, -90, 0), (0.60, 0.10, -0.05, 0.15, -95, 20),
              (0.90, 0.00, -0.28, 0.42, -100, 40), (1.15, 0.10, -0.25, 0.35, -90, 20),
              (1.35, 0.65, -0.05, 0.12, -60, 0), (1.45, 0.85, 0.0, 0, -45, 0), (1.62, 0.85, 0.0, 0, -28, 0),
              (1.78, 0.85, 0.0, 0, -5, 0), (3.0, 0.85, 0.0, 0, -5, 0)],
    }
    return Script(PITCH_DURATION, root, crouch, joints, arms, legs)


def pitch(body: Body, n_frames: int, fps: float, rng: np.random.Generator | None = None, *,
          speed: float = 1.0, jitter: float = 1.0, **_) -> list[Pose]:
    """The baseball pitch of :func:`pitch_script` (3 s at ``speed`` 1)."""
    _require(body, "pitch")
    return realise(body, pitch_script(), n_frames, fps, rng, speed=speed, jitter=jitter)


# ---------------------------------------------------------------------------
# walking

#: Walking defaults: speed (m/s), step length (m), path radius (m; a circle
#: about the origin keeps the walker in the capture volume), lateral foot
#: offset from the path (m), swing fraction of a step period, foot lift (m).
WALK_VELOCITY = 1.2
WALK_STEP = 0.62
WALK_RADIUS = 1.0
WALK_FOOT_OFFSET = 0.10
WALK_SWING = 0.8
WALK_LIFT = 0.07
#: Standing time before the first and after the last step (s).
WALK_STAND_S = 0.5
#: Arm swing (m, wrist fore-aft in the chest frame), pelvis rotation and
#: counter-rotation of the chest (deg), sideways sway of the pelvis (m).
WALK_ARM_SWING = 0.14
WALK_PELVIS_DEG = 6.0
WALK_CHEST_DEG = 5.0
WALK_SWAY = 0.025
#: Dense key spacing (s) of the walking root.
WALK_KEY_DT = 0.05


def _path(s: np.ndarray, lateral: np.ndarray | float, radius: float | None):
    """Walking path: arc length s (m), leftward offset -> x, y, heading (deg).

    A circle of ``radius`` about the origin walked anticlockwise from
    ``(0, -radius)`` facing +x, or (``radius`` None) the x axis from the origin.
    """
    s = np.asarray(s, float)
    lateral = np.broadcast_to(np.asarray(lateral, float), s.shape)
    if radius is None:
        return s, lateral.copy(), np.zeros_like(s)
    th = -np.pi / 2 + s / radius
    r = radius - lateral
    return r * np.cos(th), r * np.sin(th), np.degrees(th + np.pi / 2)


def walk_script(duration: float, velocity: float = WALK_VELOCITY, step: float = WALK_STEP,
                radius: float | None = WALK_RADIUS) -> Script:
    """Stand, walk along :func:`_path` with arm swing and pelvis motion, stop, stand."""
    Ts = step / velocity
    t0 = WALK_STAND_S
    n = int(np.floor((duration - 2 * WALK_STAND_S - WALK_SWING * Ts) / Ts))
    n = max(n, 0)
    # steps: (foot, lift-off time, s_from, s_to); odd steps right, even left
    steps = []
    for k in range(1, n + 1):
        side = "r" if k % 2 else "l"
        s_from = 0.0 if k <= 2 else (k - 2) * step
        steps.append((side, t0 + (k - 1) * Ts, s_from, k * step))
    if n >= 1:  # the trailing foot closes up beside the leading one
        side = "l" if n % 2 else "r"
        steps.append((side, t0 + n * Ts, max(n - 1, 0) * step if n >= 2 else 0.0, n * step))
    t_end_walk = (steps[-1][1] + WALK_SWING * Ts) if steps else 0.0
    legs = {}
    for side in ("r", "l"):
        lat = -WALK_FOOT_OFFSET if side == "r" else WALK_FOOT_OFFSET
        rows = []
        s_cur = 0.0
        x, y, h = _path(np.array([0.0]), lat, radius)
        rows.append((0.0, x[0], y[0], 0.0, h[0], 0.0))
        for foot, tl, sa, sb in steps:
            if foot != side:
                continue
            sw = WALK_SWING * Ts
            for frac, prog, lift in ((0.0, 0.0, 0.0), (0.25, 0.2, 0.75 * WALK_LIFT), (0.5, 0.5, WALK_LIFT),
                                     (0.75, 0.8, 0.6 * WALK_LIFT), (1.0, 1.0, 0.0)):
                ss = sa + prog * (sb - sa)
                x, y, h = _path(np.array([ss]), lat, radius)
                rows.append((tl + frac * sw, x[0], y[0], lift, h[0], 0.0))
            s_cur = sb
        x, y, h = _path(np.array([s_cur]), lat, radius)
        rows.append((max(duration, rows[-1][0] + 1e-3), x[0], y[0], 0.0, h[0], 0.0))
        legs[side] = rows
    # root arc length and sway keys, then dense world keys
    s_keys = [(0.0, 0.0), (t0, 0.0)]
    sway_keys = [(0.0, 0.0), (t0, 0.0)]
    arm_phase = [(0.0, 0.0), (t0, 0.0)]  # +1: right foot forward (left arm forward)
    for k in range(1, n + 1):
        t_land = t0 + (k - 1) * Ts + WALK_SWING * Ts
        s_keys.append((t_land + 0.1 * Ts, (k - 0.5) * step))
        stance = "l" if k % 2 else "r"
        sway_keys.append((t0 + (k - 1) * Ts + 0.4 * Ts, WALK_SWAY if stance == "l" else -WALK_SWAY))
        arm_phase.append((t_land, 1.0 if k % 2 else -1.0))
    if n >= 1:
        s_keys.append((t_end_walk + 0.3, n * step))
        sway_keys.append((t_end_walk, 0.0))
        arm_phase.append((t_end_walk + 0.2, 0.0))
    for keys in (s_keys, sway_keys, arm_phase):
        keys.append((max(duration, keys[-1][0] + 1e-3), keys[-1][1]))
    tk = np.arange(0.0, duration + WALK_KEY_DT, WALK_KEY_DT)
    s_r = curve(*_arr(s_keys))(tk)[:, 0]
    sway = curve(*_arr(sway_keys))(tk)[:, 0]
    phase = curve(*_arr(arm_phase))(tk)[:, 0]
    x, y, h = _path(s_r, sway, radius)
    moving = np.clip(np.abs(np.gradient(s_r, tk)) / velocity, 0, 1)
    root = [(tk[i], x[i], y[i], h[i], 4.0 * moving[i], 2.0 * sway[i] / WALK_SWAY * -1.0)
            for i in range(len(tk))]
    A = WALK_ARM_SWING
    arms = {
        "r": [(tk[i], ARM_REST_R[0] - A * phase[i], ARM_REST_R[1], ARM_REST_R[2] + 0.03 * abs(phase[i]),
               *ARM_REST_R[3:]) for i in range(len(tk))],
        "l": [(tk[i], ARM_REST_L[0] + A * phase[i], ARM_REST_L[1], ARM_REST_L[2] + 0.03 * abs(phase[i]),
               *ARM_REST_L[3:]) for i in range(len(tk))],
    }
    joints = {
        "waist": [(tk[i], 0.0, 0.0, WALK_PELVIS_DEG * phase[i]) for i in range(len(tk))],
        "chest": [(tk[i], 0.0, 2.0 * moving[i], -WALK_CHEST_DEG * phase[i]) for i in range(len(tk))],
        "head": [(tk[i], 0.0, -2.0 * moving[i], 0.5 * WALK_CHEST_DEG * phase[i]) for i in range(len(tk))],
        "forearm_r": [(0.0, -6.0, 0.0, 10.0)],
        "forearm_l": [(0.0, 6.0, 0.0, -10.0)],
    }
    crouch = [(0.0, 0.0)]
    if n >= 1:  # walking knees bend a little more than standing ones
        crouch += [(t0, 0.0), (t0 + Ts, 0.015), (t_end_walk, 0.015), (t_end_walk + 0.4, 0.0)]
    return Script(duration, root, crouch, joints, arms, legs)


def walk(body: Body, n_frames: int, fps: float, rng: np.random.Generator | None = None, *,
         speed: float = 1.0, jitter: float = 1.0, velocity: float = WALK_VELOCITY,
         radius: float | None = WALK_RADIUS, **_) -> list[Pose]:
    """Stand, walk a circle of ``radius`` (None: straight along +x) at ``velocity``, stop.

    The walk fills ``n_frames / fps`` seconds (at ``speed`` 1). ``rng``
    varies the walking speed and step length by a few per cent.
    """
    _require(body, "walk")
    duration = n_frames / fps * speed
    v, step = velocity, WALK_STEP
    if rng is not None and jitter > 0:
        v *= 1.0 + 0.05 * jitter * float(np.clip(rng.standard_normal(), -2, 2))
        step *= 1.0 + 0.04 * jitter * float(np.clip(rng.standard_normal(), -2, 2))
    return realise(body, walk_script(duration, v, step, radius), n_frames, fps, rng, speed=speed, jitter=jitter)


# ---------------------------------------------------------------------------
# fast motions: punches, kicks, a spinning kick (issue 10's test data)

#: Fighting guard (wrist, elbow pole in the chest frame) of an orthodox stance.
GUARD_R = (0.20, -0.08, 0.28, -0.3, -0.6, -1.0)
GUARD_L = (0.30, 0.10, 0.28, -0.2, 0.5, -1.0)
#: Orthodox stance: root heading (deg).
STANCE_HEADING = -30.0


def _neutral_feet(t, side):
    return (t, 0.0, -WALK_FOOT_OFFSET if side == "r" else WALK_FOOT_OFFSET, 0.0, 0.0, 0.0)


def punch_script() -> Script:
    """Boxing combination from an orthodox stance: jab, cross, left hook, right uppercut.

    Steps from standing into the stance, throws the four punches (fist speeds
    about 10 m/s with trunk rotation and weight transfer), steps back to
    standing. About 3.4 s.
    """
    H = STANCE_HEADING
    # feet in world (root stays near the origin)
    sr = (-0.17, -0.17)
    sl = (0.24, 0.06)
    legs = {
        "r": [_neutral_feet(0.0, "r"), _neutral_feet(0.2, "r"), (0.35, -0.08, -0.15, 0.04, -30, 0),
              (0.5, sr[0], sr[1], 0, -55, 0), (1.12, sr[0], sr[1], 0, -55, 0),
              (1.26, sr[0], sr[1], 0, -20, 0), (1.5, sr[0], sr[1], 0, -45, 0),
              (2.0, sr[0], sr[1], 0, -50, 0), (2.18, sr[0], sr[1], 0, -25, 0), (2.5, sr[0], sr[1], 0, -50, 0),
              (2.85, sr[0], sr[1], 0, -50, 0), (2.98, -0.05, -0.12, 0.04, -20, 0), (3.1, 0.0, -0.10, 0, 0, 0),
              (3.6, 0.0, -0.10, 0, 0, 0)],
        "l": [_neutral_feet(0.0, "l"), _neutral_feet(0.5, "l"), (0.62, 0.12, 0.09, 0.05, -10, 0),
              (0.75, sl[0], sl[1], 0, -15, 0), (1.55, sl[0], sl[1], 0, -15, 0), (1.74, sl[0], sl[1], 0, -40, 0),
              (1.95, sl[0], sl[1], 0, -15, 0), (3.12, sl[0], sl[1], 0, -15, 0),
              (3.25, 0.1, 0.1, 0.05, -5, 0), (3.38, 0.0, 0.10, 0, 0, 0), (3.6, 0.0, 0.10, 0, 0, 0)],
    }
    root = [(0.0, 0.0, 0.0, 0, 2, 0), (0.2, 0.0, 0.0, 0, 2, 0), (0.6, 0.03, -0.05, H, 8, 0),
            (0.78, 0.04, -0.05, H, 8, 0), (0.88, 0.07, -0.04, H + 8, 10, -2), (1.0, 0.04, -0.05, H, 8, 0),
            (1.15, 0.03, -0.06, H - 5, 6, 2), (1.26, 0.10, -0.03, H + 35, 14, -4), (1.45, 0.04, -0.05, H, 8, 0),
            (1.62, 0.04, -0.05, H + 15, 8, 3), (1.74, 0.06, -0.05, H - 30, 10, 6), (1.9, 0.04, -0.05, H, 8, 0),
            (2.05, 0.03, -0.07, H - 8, 12, 4), (2.17, 0.06, -0.04, H + 22, 2, -4), (2.35, 0.04, -0.05, H, 8, 0),
            (2.85, 0.04, -0.05, H, 8, 0), (3.38, 0.0, 0.0, 0, 2, 0), (3.6, 0.0, 0.0, 0, 2, 0)]
    crouch = [(0.0, 0.0), (0.2, 0.0), (0.75, 0.06), (2.0, 0.08), (2.05, 0.11), (2.18, 0.03), (2.4, 0.06),
              (2.85, 0.06), (3.38, 0.0), (3.6, 0.0)]
    joints = {
        "chest": [(0.0, 0, 0, 0), (0.2, 0, 0, 0), (0.6, 0, 8, -5), (0.88, -3, 8, 8), (1.0, 0, 8, -5),
                  (1.15, 0, 8, -12), (1.26, 4, 14, 25), (1.45, 0, 8, -5), (1.62, -4, 8, 10), (1.74, 6, 10, -30),
                  (1.9, 0, 8, -5), (2.05, 5, 15, -10), (2.17, -5, 0, 18), (2.35, 0, 8, -5), (2.85, 0, 8, -5),
                  (3.38, 0, 0, 0), (3.6, 0, 0, 0)],
        "head": [(0.0, 0, 0, 0), (0.2, 0, 0, 0), (0.6, 0, 10, 25), (1.26, 0, 8, -15), (1.45, 0, 10, 25),
                 (1.74, 0, 8, 45), (1.9, 0, 10, 25), (2.17, 0, 0, 0), (2.35, 0, 10, 25), (2.85, 0, 10, 25),
                 (3.38, 0, 0, 0), (3.6, 0, 0, 0)],
        "waist": [(0.0, 0, 0, 0), (0.6, 0, 5, 5), (1.26, -3, 5, 10), (1.74, 3, 5, -10), (2.17, 0, 0, 8),
                  (2.85, 0, 5, 5), (3.6, 0, 0, 0)],
        "forearm_r": [(0.0, -6, 0, 10), (0.6, -8, 0, 60), (1.18, -8, 0, 60), (1.26, -4, 0, 85),
                      (1.45, -8, 0, 60), (2.05, -8, 0, 0), (2.17, -8, 0, -20), (2.35, -8, 0, 60),
                      (3.6, -6, 0, 10)],
        "forearm_l": [(0.0, 6, 0, -10), (0.6, 8, 0, -60), (0.8, 8, 0, -60), (0.88, 4, 0, -85), (1.0, 8, 0, -60),
                      (1.62, 8, 0, -40), (1.74, 8, 0, -80), (1.9, 8, 0, -60), (3.6, 6, 0, -10)],
    }
    arms = {
        "r": [(0.0,) + ARM_REST_R, (0.2,) + ARM_REST_R, (0.75,) + GUARD_R, (1.13,) + GUARD_R,
              (1.29, 0.52, -0.07, 0.30, -0.3, -1.0, -0.6), (1.42,) + GUARD_R, (2.0,) + GUARD_R,
              (2.06, 0.22, -0.12, 0.06, -0.2, -0.3, -1.0), (2.17, 0.34, -0.04, 0.42, 0.0, -0.3, -1.0),
              (2.32,) + GUARD_R, (2.85,) + GUARD_R, (3.35,) + ARM_REST_R, (3.6,) + ARM_REST_R],
        "l": [(0.0,) + ARM_REST_L, (0.2,) + ARM_REST_L, (0.75,) + GUARD_L, (0.8,) + GUARD_L,
              (0.89, 0.50, 0.12, 0.31, -0.2, 0.6, -1.0), (0.99,) + GUARD_L, (1.52,) + GUARD_L,
              (1.62, 0.22, 0.36, 0.30, 0.0, 1.0, 0.2), (1.79, 0.38, 0.02, 0.30, -0.2, 1.0, 0.3),
              (1.9,) + GUARD_L, (2.85,) + GUARD_L, (3.35,) + ARM_REST_L, (3.6,) + ARM_REST_L],
    }
    return Script(3.6, root, crouch, joints, arms, legs)


def kick_script() -> Script:
    """Karate kicks from an orthodox stance: right front kick, then right roundhouse.

    Chamber, snap (foot about 11 m/s), re-chamber, set down; the roundhouse
    pivots on the front foot. About 3.2 s.
    """
    H = STANCE_HEADING
    sr = (-0.17, -0.17)
    sl = (0.24, 0.06)
    legs = {
        "r": [_neutral_feet(0.0, "r"), _neutral_feet(0.2, "r"), (0.35, -0.08, -0.15, 0.04, -30, 0),
              (0.5, sr[0], sr[1], 0, -55, 0), (0.85, sr[0], sr[1], 0, -55, 0),
              (0.97, 0.05, -0.12, 0.30, -10, 40), (1.04, 0.20, -0.10, 0.42, 0, 60),
              (1.13, 0.72, -0.06, 0.70, 0, 25), (1.22, 0.22, -0.10, 0.42, 0, 60),
              (1.36, 0.0, -0.15, 0.10, -30, 20), (1.46, sr[0], sr[1], 0, -55, 0), (1.75, sr[0], sr[1], 0, -55, 0),
              (1.9, -0.05, -0.38, 0.30, -40, 0), (2.0, 0.10, -0.45, 0.45, 0, 0),
              (2.12, 0.60, -0.12, 0.52, 90, 0), (2.24, 0.20, -0.38, 0.45, 40, 0),
              (2.38, 0.0, -0.25, 0.12, -30, 0), (2.5, sr[0], sr[1], 0, -55, 0), (2.85, sr[0], sr[1], 0, -55, 0),
              (2.98, -0.05, -0.12, 0.04, -20, 0), (3.1, 0.0, -0.10, 0, 0, 0), (3.5, 0.0, -0.10, 0, 0, 0)],
        "l": [_neutral_feet(0.0, "l"), _neutral_feet(0.5, "l"), (0.62, 0.12, 0.09, 0.05, -10, 0),
              (0.75, sl[0], sl[1], 0, -15, 0), (1.8, sl[0], sl[1], 0, -15, 0), (2.0, sl[0], sl[1], 0, 35, 0),
              (2.12, sl[0], sl[1], 0, 60, 0), (2.4, sl[0], sl[1], 0, 10, 0), (2.55, sl[0], sl[1], 0, -15, 0),
              (3.12, sl[0], sl[1], 0, -15, 0), (3.25, 0.1, 0.1, 0.05, -5, 0), (3.38, 0.0, 0.10, 0, 0, 0),
              (3.5, 0.0, 0.10, 0, 0, 0)],
    }
    root = [(0.0, 0.0, 0.0, 0, 2, 0), (0.2, 0.0, 0.0, 0, 2, 0), (0.75, 0.03, -0.05, H, 5, 0),
            (0.85, 0.06, -0.02, H, 5, 0), (1.0, 0.10, 0.02, H + 15, -5, 2), (1.13, 0.12, 0.03, H + 25, -12, 3),
            (1.25, 0.10, 0.02, H + 15, -5, 2), (1.46, 0.04, -0.04, H, 5, 0), (1.75, 0.06, -0.02, H, 5, 0),
            (2.0, 0.14, 0.03, 35, -5, 10), (2.12, 0.16, 0.04, 70, -8, 25), (2.24, 0.14, 0.03, 50, -5, 12),
            (2.48, 0.05, -0.04, H, 5, 0), (2.85, 0.05, -0.04, H, 5, 0), (3.38, 0.0, 0.0, 0, 2, 0),
            (3.5, 0.0, 0.0, 0, 2, 0)]
    crouch = [(0.0, 0.0), (0.2, 0.0), (0.75, 0.05), (0.85, 0.05), (1.05, 0.02), (1.45, 0.05), (1.9, 0.03),
              (2.12, 0.0), (2.48, 0.05), (2.85, 0.05), (3.38, 0.0), (3.5, 0.0)]
    joints = {
        "chest": [(0.0, 0, 0, 0), (0.2, 0, 0, 0), (0.6, 0, 5, -5), (1.09, 2, -8, -15), (1.42, 0, 5, -5),
                  (2.12, -8, 0, -25), (2.48, 0, 5, -5), (2.85, 0, 5, -5), (3.38, 0, 0, 0), (3.5, 0, 0, 0)],
        "head": [(0.0, 0, 0, 0), (0.2, 0, 0, 0), (0.6, 0, 5, 25), (1.09, 0, 10, 5), (1.42, 0, 5, 25),
                 (2.12, 10, 5, -45), (2.48, 0, 5, 25), (2.85, 0, 5, 25), (3.38, 0, 0, 0), (3.5, 0, 0, 0)],
        "waist": [(0.0, 0, 0, 0), (0.6, 0, 3, 5), (1.13, -3, -8, 12), (1.46, 0, 3, 5), (2.12, -8, -5, 20),
                  (2.48, 0, 3, 5), (3.5, 0, 0, 0)],
        "forearm_r": [(0.0, -6, 0, 10), (0.6, -8, 0, 60), (3.0, -8, 0, 60), (3.5, -6, 0, 10)],
        "forearm_l": [(0.0, 6, 0, -10), (0.6, 8, 0, -60), (3.0, 8, 0, -60), (3.5, 6, 0, -10)],
        "shin_r": [(0.0, 0, 0, 0), (1.04, 0, 0, 10), (1.13, 0, 0, 0), (2.0, 0, 0, 15), (2.12, 0, 0, 5),
                   (2.5, 0, 0, 0), (3.5, 0, 0, 0)],
    }
    low_r = (0.05, -0.30, 0.05, -0.4, -0.5, -1.0)
    arms = {
        "r": [(0.0,) + ARM_REST_R, (0.2,) + ARM_REST_R, (0.75,) + GUARD_R, (0.95,) + GUARD_R,
              (1.13,) + low_r, (1.35,) + GUARD_R, (1.9,) + GUARD_R, (2.12,) + low_r, (2.38,) + GUARD_R,
              (2.85,) + GUARD_R, (3.3,) + ARM_REST_R, (3.5,) + ARM_REST_R],
        "l": [(0.0,) + ARM_REST_L, (0.2,) + ARM_REST_L, (0.75,) + GUARD_L, (2.85,) + GUARD_L,
              (3.3,) + ARM_REST_L, (3.5,) + ARM_REST_L],
    }
    return Script(3.5, root, crouch, joints, arms, legs)


def _spin_root(t0: float, t1: float, h0: float, h1: float, pivot, start, n: int = 16):
    """Dense root keys turning from heading h0 to h1 (deg) about a pivot point."""
    out = []
    u = np.linspace(0.0, 1.0, n)
    ease = u * u * (3 - 2 * u)
    p = np.asarray(pivot, float)
    r0 = np.asarray(start, float) - p
    for k in range(n):
        dh = np.radians((h1 - h0) * ease[k])
        c, s = np.cos(dh), np.sin(dh)
        q = p + np.array([c * r0[0] - s * r0[1], s * r0[0] + c * r0[1]])
        out.append((t0 + (t1 - t0) * u[k], q[0], q[1], h0 + (h1 - h0) * ease[k]))
    return out


#: Time scale of the spinning phase as keyed (smaller is faster).
SPIN_TEMPO = 0.85


def spin_script() -> Script:
    """Spinning hook kick: a full turn on the left foot, right leg sweeping at chest height.

    From standing, step the left foot forward, spin clockwise 360 degrees on
    it while the right leg extends and whips round (foot about 11 m/s), set
    it down and step back to standing. About 2.8 s.
    """
    H = STANCE_HEADING
    pivot = (0.22, 0.02)
    start = (0.04, -0.05)
    spin = _spin_root(0.62, 1.42, H, H - 360.0, pivot, start)
    root = [(0.0, start[0], start[1], H, 2, 0), (0.6, start[0], start[1], H, 5, 0)]
    pitch_roll = {0.62: (5, 0), 0.9: (0, -10), 1.05: (-5, -25), 1.2: (0, -15), 1.42: (5, 0)}
    pr = curve(np.array(list(pitch_roll)), np.array(list(pitch_roll.values())))
    for (tt, x, y, h) in spin:
        p_, r_ = pr(np.array([tt]))[0]
        root.append((tt, x, y, h, p_, r_))
    end = spin[-1]
    root += [(2.4, end[1], end[2], end[3], 2, 0), (2.8, end[1], end[2], end[3], 2, 0)]
    # right leg in the heading frame (root static while it is planted)
    legs = {
        "r": [(0.0, -0.05, -0.10, 0, 0, 0), (0.62, -0.05, -0.10, 0, 0, 0), (0.8, -0.15, -0.20, 0.15, -20, 10),
              (0.95, -0.35, -0.45, 0.40, 0, 20), (1.05, -0.05, -0.80, 0.62, 0, 20),
              (1.13, 0.45, -0.55, 0.60, 0, 20), (1.25, 0.25, -0.25, 0.30, -20, 20),
              (1.42, -0.05, -0.12, 0, 0, 0), (2.8, -0.05, -0.12, 0, 0, 0)],
        "l": [(0.0, 0.0, 0.10, 0, H, 0), (0.15, 0.0, 0.10, 0, H, 0), (0.3, 0.12, 0.06, 0.05, H, 0),
              (0.45, pivot[0], pivot[1], 0, H, 0), (0.62, pivot[0], pivot[1], 0, H, 0),
              (0.9, pivot[0], pivot[1], 0, H - 110, 0), (1.1, pivot[0], pivot[1], 0, H - 250, 0),
              (1.42, pivot[0], pivot[1], 0, H - 360, 0), (1.9, pivot[0], pivot[1], 0, H - 360, 0),
              (2.05, 0.12, 0.06, 0.05, H - 360, 0), (2.2, 0.0, 0.10, 0, H - 360, 0),
              (2.8, 0.0, 0.10, 0, H - 360, 0)],
    }
    # the left foot's neutral position is relative to the final root; fix in world
    h = np.radians(end[3])
    c, s = np.cos(h), np.sin(h)
    nl = np.array([end[1], end[2]]) + np.array([c * 0.0 - s * 0.10, s * 0.0 + c * 0.10])
    legs["l"] = [r if r[0] < 2.0 else (r[0], nl[0], nl[1]) + r[3:] for r in legs["l"]]
    hs = np.radians(H)
    n0 = np.array(start) + np.array([-np.sin(hs) * 0.10, np.cos(hs) * 0.10])
    legs["l"] = [r if r[0] > 0.2 else (r[0], n0[0], n0[1]) + r[3:] for r in legs["l"]]
    crouch = [(0.0, 0.0), (0.6, 0.06), (0.9, 0.03), (1.1, 0.0), (1.42, 0.06), (2.2, 0.02), (2.8, 0.0)]
    joints = {
        "chest": [(0.0, 0, 0, 0), (0.6, 0, 5, 10), (0.9, -5, 5, -20), (1.05, -10, 10, -30), (1.2, -5, 5, -10),
                  (1.42, 0, 5, 0), (2.4, 0, 0, 0), (2.8, 0, 0, 0)],
        "head": [(0.0, 0, 0, 0), (0.6, 0, 5, 10), (0.85, 0, 5, -60), (1.05, 5, 0, -40), (1.2, 0, 5, 0),
                 (2.4, 0, 0, 0), (2.8, 0, 0, 0)],
        "waist": [(0.0, 0, 0, 0), (0.6, 0, 3, 5), (1.05, 5, -10, 10), (1.42, 0, 3, 0), (2.8, 0, 0, 0)],
        "forearm_r": [(0.0, -6, 0, 10), (0.6, -8, 0, 60), (2.3, -8, 0, 60), (2.8, -6, 0, 10)],
        "forearm_l": [(0.0, 6, 0, -10), (0.6, 8, 0, -60), (2.3, 8, 0, -60), (2.8, 6, 0, -10)],
    }
    arms = {
        "r": [(0.0,) + ARM_REST_R, (0.5,) + GUARD_R, (0.9, 0.25, -0.12, 0.15, -0.5, -0.5, -1.0),
              (1.05, 0.10, -0.35, 0.05, -0.3, -0.5, -1.0), (1.3,) + GUARD_R, (2.2,) + GUARD_R,
              (2.7,) + ARM_REST_R, (2.8,) + ARM_REST_R],
        "l": [(0.0,) + ARM_REST_L, (0.5,) + GUARD_L, (0.9, 0.25, 0.15, 0.15, -0.5, 0.5, -1.0),
              (1.05, 0.15, 0.40, 0.05, -0.3, 0.5, -1.0), (1.3,) + GUARD_L, (2.2,) + GUARD_L,
              (2.7,) + ARM_REST_L, (2.8,) + ARM_REST_L],
    }
    # tempo of the spin phase (0.62 s .. 1.42 s as keyed)
    k = SPIN_TEMPO

    def u(t):
        return t if t <= 0.62 else (0.62 + (t - 0.62) * k if t <= 1.42 else t - (1 - k) * 0.8)

    def remap(rows):
        return [(u(r[0]),) + tuple(r[1:]) for r in rows]

    return Script(u(2.8), remap(root), remap(crouch), {n: remap(r) for n, r in joints.items()},
                  {n: remap(r) for n, r in arms.items()}, {n: remap(r) for n, r in legs.items()},
                  leg_frames={"r": "heading"})


def punch(body: Body, n_frames: int, fps: float, rng: np.random.Generator | None = None, *,
          speed: float = 1.0, jitter: float = 1.0, **_) -> list[Pose]:
    """Jab, cross, hook and uppercut (:func:`punch_script`); fists about 10 m/s."""
    _require(body, "punch")
    return realise(body, punch_script(), n_frames, fps, rng, speed=speed, jitter=jitter)


def kick(body: Body, n_frames: int, fps: float, rng: np.random.Generator | None = None, *,
         speed: float = 1.0, jitter: float = 1.0, **_) -> list[Pose]:
    """Front kick and roundhouse (:func:`kick_script`); the foot about 11 m/s."""
    _require(body, "kick")
    return realise(body, kick_script(), n_frames, fps, rng, speed=speed, jitter=jitter)


def spin(body: Body, n_frames: int, fps: float, rng: np.random.Generator | None = None, *,
         speed: float = 1.0, jitter: float = 1.0, **_) -> list[Pose]:
    """Spinning hook kick (:func:`spin_script`); the foot about 11 m/s."""
    _require(body, "spin")
    return realise(body, spin_script(), n_frames, fps, rng, speed=speed, jitter=jitter)


spin_kick = spin


# ---------------------------------------------------------------------------
# cartwheel: a sideways roll through hands-down inverted support

#: Cartwheel timing (s): natural duration; the roll about the forward axis
#: runs from CARTWHEEL_ROLL_S[0] to CARTWHEEL_ROLL_S[1].
CARTWHEEL_DURATION = 1.5
#: The roll about the forward axis (deg; negative rolls the head towards the
#: subject's left, +y, the direction of travel): from CARTWHEEL_ROLL_S[0] to
#: [1], its rate eased in (the lean: slow while the body is tall over one
#: foot) and out over CARTWHEEL_ROLL_RAMP_S, about 330 deg/s in between.
CARTWHEEL_ROLL_S = (0.06, 1.46)
CARTWHEEL_ROLL_RAMP_S = (0.4, 0.25)


def _cartwheel_roll_keys(step: float = 0.04) -> tuple:
    """(t, roll deg) keys of the roll: its rate a plateau with cosine ramps, integrated."""
    t0, t1 = CARTWHEEL_ROLL_S
    r_in, r_out = CARTWHEEL_ROLL_RAMP_S
    tt = np.linspace(t0, t1, int(round((t1 - t0) / 0.001)) + 1)
    rate = ((0.5 - 0.5 * np.cos(np.pi * np.clip((tt - t0) / r_in, 0, 1)))
            * (0.5 - 0.5 * np.cos(np.pi * np.clip((t1 - tt) / r_out, 0, 1))))
    ang = np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * np.diff(tt))])
    ang *= -360.0 / ang[-1]
    keys = np.arange(t0, t1 + 1e-9, step)
    keys[-1] = t1
    vals = np.interp(keys, tt, ang)
    return ((0.0, 0.0),) + tuple((float(k), float(v)) for k, v in zip(keys, vals)) + ((CARTWHEEL_DURATION, -360.0),)


CARTWHEEL_ROLL = _cartwheel_roll_keys()

#: Arm elevation in the frontal plane (deg from hanging; 180 = straight up),
#: per side: both go overhead, the leading (left) arm reaches down towards
#: the floor as the body bends into it, the trailing (right) arm as the body
#: comes up over the right foot, and both end overhead (a gymnast's finish).
CARTWHEEL_ARMS = {"l": ((0.0, 6.0), (0.24, 165.0), (0.5, 125.0), (0.82, 170.0), (1.5, 166.0)),
                  "r": ((0.0, 6.0), (0.24, 165.0), (0.82, 170.0), (1.1, 125.0), (1.4, 166.0), (1.5, 166.0))}
#: Hip abduction (deg) of the leading (left) and trailing (right) legs.
CARTWHEEL_LEGS = {"l": ((0.0, 0.0), (0.04, 0.0), (0.2, 20.0), (0.5, 40.0), (0.75, 44.0), (1.0, 45.0),
                        (1.24, 32.0), (1.5, 2.0)),
                  "r": ((0.0, 0.0), (0.3, 0.0), (0.6, 42.0), (0.9, 48.0), (1.1, 46.0), (1.34, 4.0),
                        (1.5, 2.0))}
#: Knee flexion (deg): nearly straight, softer at push-off and landing.
CARTWHEEL_KNEES = {"l": ((0.0, 4.0), (0.3, 6.0), (0.5, 18.0), (0.7, 6.0), (1.2, 6.0), (1.5, 4.0)),
                   "r": ((0.0, 4.0), (0.5, 8.0), (0.8, 5.0), (1.1, 16.0), (1.35, 10.0), (1.5, 4.0))}
#: Lateral bend (deg, rx) of chest and waist: the chest bends into the
#: leading side (negative: towards the left) and the pelvis tilts the leading
#: leg up to meet it, so that the hand reaches the floor about 1 m from the
#: foot; straight through the handstand; the mirror image to come up.
CARTWHEEL_BEND = {"chest": ((0.0, 0.0), (0.14, 0.0), (0.42, -32.0), (0.58, -28.0), (0.82, 0.0), (1.0, 28.0),
                            (1.12, 32.0), (1.36, 0.0), (1.5, 0.0)),
                  "waist": ((0.0, 0.0), (0.12, 0.0), (0.36, 23.0), (0.56, 20.0), (0.82, 0.0), (1.0, -20.0),
                            (1.12, -23.0), (1.36, 0.0), (1.5, 0.0))}
#: Default facing direction (deg): the cartwheel travels along the diagonal
#: between two cameras of the default ring, where all four views see it.
CARTWHEEL_HEADING = 45.0


def cartwheel(body: Body, n_frames: int, fps: float, rng: np.random.Generator | None = None, *,
              speed: float = 1.0, jitter: float = 1.0, heading: float = CARTWHEEL_HEADING,
              centre=(0.0, 0.0), **_) -> list[Pose]:
    """A cartwheel to the left: stand, arms up, roll sideways over the hands, land, stand (1.5 s).

    The body rotates 360 degrees about its forward axis (``heading``, deg)
    and travels about 3 m towards its left, the path centred on ``centre``
    (world x, y): the left leg lifts sideways, the body leans over it
    onto the left foot, bends sideways down onto the left hand, then the right
    hand, passes through an inverted straddle (arms overhead, legs spread),
    lands on the right foot, comes upright on it and sets the left foot down,
    arms still overhead (a gymnast's finish).

    Contacts are not scripted: the limbs and the roll are keyed in the body
    frame, and the root follows from the floor by rolling without slipping
    (a rimless wheel whose spokes are the four limbs): every frame the lowest
    vertex touches the floor, and the vertex in contact does not move
    horizontally from one frame to the next. So nothing passes through the
    floor, something always touches it, and support passes foot, hand, hand,
    foot as the geometry dictates.
    """
    _check_sampling(body, "cartwheel", n_frames, fps, speed)
    idx = body.index
    F = int(n_frames)
    dur = CARTWHEEL_DURATION
    warp = _time_warp(rng if jitter > 0 else None, dur, JITTER_TIME * jitter)
    t = np.minimum(np.arange(F) * speed / fps, dur)

    def track(rows, sigma_deg=0.0):
        a = np.asarray(rows, float)
        v = curve(warp(a[:, 0]), a[:, 1:])(t)
        if rng is not None and jitter > 0 and sigma_deg > 0:
            v = v + _smooth_noise(rng, dur, v.shape[1], np.full(v.shape[1], sigma_deg * jitter))(t)
        return v[:, 0] if v.shape[1] == 1 else v

    P = len(body.parts)
    R = np.tile(np.eye(3), (F, P, 1, 1))
    zero = np.zeros(F)
    roll = track(CARTWHEEL_ROLL)
    pitch_fwd = track(((0.0, 2.0), (0.5, 6.0), (1.2, 6.0), (1.5, 2.0)), JITTER_DEG)
    R[:, idx["abdomen"]] = angles_to_matrices(np.stack([roll, pitch_fwd, np.full(F, heading)], 1), root=True)
    for name, rows in CARTWHEEL_BEND.items():
        lo, hi = JOINT_LIMITS_DEG[name][0]
        rx = np.clip(track(rows, JITTER_DEG), lo, hi)
        R[:, idx[name]] = angles_to_matrices(np.stack([rx, zero, zero], 1))
    # the head turns a little towards the hands while it leans in, looks through the arms when inverted
    head = np.stack([track(((0.0, 0.0), (0.3, 0.0), (0.5, -15.0), (0.82, 0.0), (1.1, 12.0), (1.4, 0.0),
                            (1.5, 0.0)), JITTER_DEG),
                     track(((0.0, 0.0), (0.3, 5.0), (0.8, 15.0), (1.3, 5.0), (1.5, 0.0)), JITTER_DEG),
                     track(((0.0, 0.0), (0.4, 20.0), (0.8, 10.0), (1.2, -10.0), (1.5, 0.0)), JITTER_DEG)], 1)
    R[:, idx["head"]] = angles_to_matrices(np.clip(head, [l[0] for l in JOINT_LIMITS_DEG["head"]],
                                                   [l[1] for l in JOINT_LIMITS_DEG["head"]]))
    for side, sgn in (("r", -1.0), ("l", 1.0)):
        # arms straight up the sides in the frontal plane, elbows nearly locked
        el = track(CARTWHEEL_ARMS[side], JITTER_DEG)
        R[:, idx[f"upper_arm_{side}"]] = angles_to_matrices(np.stack([sgn * np.minimum(el, 172.0), zero, zero], 1))
        elbow = -track(((0.0, 12.0), (0.3, 6.0), (1.5, 6.0)), 1.0)
        R[:, idx[f"forearm_{side}"]] = angles_to_matrices(
            np.stack([np.full(F, sgn * 6.0), np.minimum(elbow, 0.0), np.full(F, -sgn * 10.0)], 1))
        ab = np.clip(track(CARTWHEEL_LEGS[side], JITTER_DEG), 0.0, 60.0)
        R[:, idx[f"thigh_{side}"]] = angles_to_matrices(np.stack([sgn * ab, zero, zero], 1))
        knee = np.clip(track(CARTWHEEL_KNEES[side], 1.0), 0.0, 40.0)
        R[:, idx[f"shin_{side}"]] = angles_to_matrices(np.stack([zero, knee, zero], 1))
    # the root from the floor: roll without slipping over the lowest vertex
    T = fk_batch(body, R, np.zeros((F, 3)))
    V = world_vertices(body, T)  # (F, V, 3) relative to the root
    low = np.argmin(V[:, :, 2], axis=1)
    t_root = np.zeros((F, 3))
    t_root[:, 2] = -V[np.arange(F), low, 2]
    for f in range(1, F):
        a = low[f]
        t_root[f, :2] = t_root[f - 1, :2] - (V[f, a, :2] - V[f - 1, a, :2])
    # centre the path (the travel the whole script would cover, whatever n_frames)
    full = _cartwheel_travel(body, heading) if F < 2 or t[-1] < dur else t_root[-1, :2] - t_root[0, :2]
    shift = np.asarray(centre, float) - 0.5 * full
    if rng is not None and jitter > 0:
        shift = shift + JITTER_M * jitter * rng.standard_normal(2)
    t_root[:, :2] += shift - t_root[0, :2]
    return arrays_to_poses(R, t_root)


def _cartwheel_travel(body: Body, heading: float) -> np.ndarray:
    """(2,) root displacement of the whole (unjittered) cartwheel at 60 frames/s."""
    n = int(round(CARTWHEEL_DURATION * 60.0)) + 1
    p = cartwheel(body, n, 60.0, None, heading=heading)
    return p[-1].t_root[:2] - p[0].t_root[:2]


# ---------------------------------------------------------------------------
# long sequences: clips joined by smooth transitions

#: Shortest transition between two clips (s), and the turning rate (deg/s)
#: that lengthens a transition which must also turn the body.
TRANSITION_S = 0.4
TURN_RATE_DEG_S = 180.0
#: Beyond this distance (m) from the volume centre a clip that travels is
#: turned so that it travels back towards the centre.
DRIFT_RADIUS = 0.8
#: A clip whose root travels less than this (m) is not steered.
STEER_MIN_TRAVEL = 0.2
#: Turns tried when steering a clip back towards the centre.
STEER_CANDIDATES = 24


def root_heading(body: Body, pose: Pose) -> float:
    """Heading (rad) of the root's x axis projected on the floor."""
    R = pose.R_local[int(np.flatnonzero(body.parent_index < 0)[0])]
    return float(np.arctan2(R[1, 0], R[0, 0]))


def yaw_poses(body: Body, poses: list[Pose], yaw: float, from_xy, to_xy) -> list[Pose]:
    """Rotate a clip by ``yaw`` (rad) about the vertical through ``from_xy`` and move that point to ``to_xy``."""
    from .rotations import rot_z

    root = int(np.flatnonzero(body.parent_index < 0)[0])
    Rz = rot_z(yaw)
    f = np.array([from_xy[0], from_xy[1], 0.0])
    t = np.array([to_xy[0], to_xy[1], 0.0])
    out = []
    for p in poses:
        R = p.R_local.copy()
        R[root] = Rz @ p.R_local[root]
        out.append(Pose(R, Rz @ (p.t_root - f) + t))
    return out


def blend_poses(a: Pose, b: Pose, w: float) -> Pose:
    """Per-part slerp of local rotations and lerp of the root position (w=0: a, 1: b)."""
    from .rotations import exp_so3, log_so3

    R = np.empty_like(a.R_local)
    for j in range(len(R)):
        R[j] = a.R_local[j] @ exp_so3(w * log_so3(a.R_local[j].T @ b.R_local[j]))
    return Pose(R, (1 - w) * a.t_root + w * b.t_root)


def clearance(body: Body, poses: list[Pose]) -> np.ndarray:
    """(F,) height (m) of the lowest body vertex above the floor."""
    R, t = poses_to_arrays(poses)
    return world_vertices(body, fk_batch(body, R, t))[:, :, 2].min(axis=1)


def append_clip(body: Body, seq: list[Pose], clip: list[Pose], fps: float,
                transition_s: float = TRANSITION_S, centre=(0.0, 0.0),
                drift_radius: float = DRIFT_RADIUS) -> list[Pose]:
    """Append ``clip`` to ``seq`` with a smooth transition (returns the new list).

    The clip is re-anchored: turned about the vertical and moved so that it
    starts where ``seq`` ends, keeping the heading when its root path then
    stays within ``drift_radius`` of ``centre``, else turned to keep its path
    closest to the centre on average (of :data:`STEER_CANDIDATES` turns).
    The transition (at least
    ``transition_s``, longer when it must turn the body) blends the poses
    (slerp) and keeps the lowest vertex on the floor as at its two ends.
    """
    if not seq:
        return [p.copy() for p in clip]
    A = seq[-1]
    pA = A.t_root[:2]
    pB = clip[0].t_root[:2]
    yaw = root_heading(body, A) - root_heading(body, clip[0])
    path = np.array([p.t_root[:2] for p in clip]) - pB
    c = np.asarray(centre, float)

    def dist(y):
        cs, sn = np.cos(y), np.sin(y)
        return np.linalg.norm(pA + path @ np.array([[cs, sn], [-sn, cs]]) - c, axis=1)

    if np.ptp(path, axis=0).max() > STEER_MIN_TRAVEL and dist(yaw).max() > drift_radius:
        cands = yaw + np.linspace(0, 2 * np.pi, STEER_CANDIDATES, endpoint=False)
        yaw = float(cands[int(np.argmin([dist(y).mean() for y in cands]))])
    moved = yaw_poses(body, clip, yaw, pB, pA)
    dh = np.degrees(np.angle(np.exp(1j * (root_heading(body, moved[0]) - root_heading(body, A)))))
    n_t = int(round(max(transition_s, abs(dh) / TURN_RATE_DEG_S) * fps))
    trans = []
    if n_t > 0:
        c = clearance(body, [A, moved[0]])
        ws = [(k / (n_t + 1)) for k in range(1, n_t + 1)]
        ws = [w * w * (3 - 2 * w) for w in ws]
        trans = [blend_poses(A, moved[0], w) for w in ws]
        got = clearance(body, trans)
        want = np.array([(1 - w) * c[0] + w * c[1] for w in ws])
        for p, g, wz in zip(trans, got, want):
            p.t_root[2] += wz - g
    return seq + trans + moved


def concat(body: Body, clips: list[list[Pose]], fps: float, transition_s: float = TRANSITION_S,
           centre=(0.0, 0.0)) -> list[Pose]:
    """Join clips with :func:`append_clip` transitions."""
    seq: list[Pose] = []
    for clip in clips:
        seq = append_clip(body, seq, clip, fps, transition_s, centre)
    return seq


@dataclass(frozen=True)
class MotionSpec:
    """A built-in motion: its function, natural duration (s) and intended frame rate."""

    fn: Callable
    duration: float
    fps: float
    about: str


#: Motions a long sequence draws from by default (walk and the fast ones).
LONG_CLIPS = ("walk", "pitch", "punch", "kick", "spin")
#: Walking clip length range (s) and path radius (m) in long sequences.
LONG_WALK_S = (3.0, 5.0)
LONG_WALK_RADIUS = 0.7


def long_sequence(body: Body, n_frames: int, fps: float, rng: np.random.Generator | None = None, *,
                  clips=LONG_CLIPS, extra_clips: list[list[Pose]] | None = None, speed: float = 1.0,
                  **_) -> list[Pose]:
    """``n_frames`` of built-in clips (and ``extra_clips``, e.g. BVH) in random order, joined smoothly.

    No clip follows itself; every clip is a fresh seeded performance.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    _require(body, "long")
    pool = list(clips) + [f"extra:{i}" for i in range(len(extra_clips or []))]
    if not pool:
        raise InputError("motion long: no clips to draw from")
    seq: list[Pose] = []
    last = None
    while len(seq) < n_frames:
        choices = [c for c in pool if c != last] or pool
        name = choices[int(rng.integers(len(choices)))]
        last = name
        if name.startswith("extra:"):
            clip = extra_clips[int(name.split(":")[1])]
        else:
            spec = MOTIONS[name]
            kw = {}
            dur = spec.duration
            if name == "walk":
                dur = float(rng.uniform(*LONG_WALK_S))
                kw["radius"] = LONG_WALK_RADIUS
            clip = spec.fn(body, max(1, int(round(dur * fps / speed))), fps, rng, speed=speed, **kw)
        seq = append_clip(body, seq, clip, fps)
    return seq[:n_frames]


MOTIONS: dict[str, MotionSpec] = {
    "arm_lift": MotionSpec(arm_lift, ARM_LIFT_TIMES[-1], 30.0, "right arm lifts to point at camera 1 (paper 3.2)"),
    "pitch": MotionSpec(pitch, PITCH_DURATION, 30.0, "baseball pitch, all 39 parameters (paper 3.3)"),
    "walk": MotionSpec(walk, 6.0, 30.0, "walk a circle of 1 m radius from standing, and stop"),
    "punch": MotionSpec(punch, 3.6, 60.0, "jab, cross, hook, uppercut (fists ~11 m/s)"),
    "kick": MotionSpec(kick, 3.5, 60.0, "front kick and roundhouse (foot ~11 m/s)"),
    "spin": MotionSpec(spin, 2.8 - (1 - SPIN_TEMPO) * 0.8, 120.0, "spinning hook kick (foot ~11 m/s)"),
    "cartwheel": MotionSpec(cartwheel, CARTWHEEL_DURATION, 60.0,
                            "cartwheel to the left through inverted hand support"),
    "long": MotionSpec(long_sequence, 100.0, 30.0, "built-in clips joined by smooth transitions"),
}
MOTIONS["spin_kick"] = MOTIONS["spin"]


def builtin(name: str) -> MotionSpec:
    """The :class:`MotionSpec` of a built-in motion; InputError naming the choices."""
    spec = MOTIONS.get(name)
    if spec is None:
        raise InputError(f"unknown motion {name!r}: use one of {', '.join(MOTIONS)} or a .bvh file")
    return spec
