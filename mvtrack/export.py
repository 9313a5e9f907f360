"""Exports of tracked poses: BVH (animation), TRC and C3D (marker trajectories), CSV.

Pure writers: each takes the body model, an iterable of
:class:`~mvtrack.posefile.PoseFrame` (streamed; a pose file read with
:class:`~mvtrack.posefile.PoseReader`) and the frame rate, and writes one file
atomically (``-`` writes to stdout).

Frames are placed on the regular time line ``frame / fps`` from the first pose
frame on; frame numbers must increase. A frame number that is missing from the
pose file, or a frame whose ``status`` is not ``ok``, is a *gap*: TRC writes
empty fields, C3D invalid points (residual -1), CSV the pose as tracked with its
status. BVH has no gaps: a missing frame repeats the previous pose and a frame
that is not ok is written as tracked (its status is in the pose file).

Axis conventions (``up``): ``"z"`` writes mvtrack's world axes unchanged (z up,
the subject facing +x at rest); ``"y"`` maps world ``(x, y, z)`` to
``(y, z, x)`` (a proper rotation): y up, the rest subject facing +z, its left
towards +x — the convention of BVH tools (Blender, MotionBuilder) and OpenSim.

BVH (:func:`write_bvh`): the body tree as the hierarchy, root with 6 channels
(``Xposition Yposition Zposition`` then the rotation channels), 3 rotation
channels per joint in the order ``order`` (default ``ZXY``: ``R = Rz Rx Ry``,
intrinsic, angles in degrees), End Sites at the distal marker of each leaf part.
The BVH rest pose is the body's rest pose (every part frame parallel to the
world); offsets are the body's joint offsets; the root's OFFSET is zero and its
position channels hold the absolute root position. Lengths in ``units``
(default cm).
"""

from __future__ import annotations

import contextlib
import csv
import io
import logging
import os
import shutil
import sys
import tempfile
import warnings
from typing import IO, Iterable, Iterator

import numpy as np

from .errors import InputError, OutputError
from .fileio import atomic_open
from .kinematics import forward_kinematics, markers_world, pose_from_world
from .posefile import PoseFrame

log = logging.getLogger(__name__)

FORMATS = ("bvh", "trc", "c3d", "csv")
UP_AXES = ("y", "z")
#: Default up axis per format: BVH tools and OpenSim expect y; C3D labs z.
DEFAULT_UP = {"bvh": "y", "trc": "z", "c3d": "z", "csv": "z"}
UNITS = {"m": 1.0, "cm": 100.0, "mm": 1000.0}
BVH_ORDERS = ("zxy", "zyx", "xyz", "xzy", "yxz", "yzx")
DEFAULT_BVH_ORDER = "zxy"
DEFAULT_BVH_UNITS = "cm"
#: Euler order of the joint angles in CSV files and plots: R = Rx Ry Rz (intrinsic).
JOINT_ANGLE_ORDER = "xyz"
#: Largest distance (m) between a pose's child origins and those its body's
#: joints imply: more means the pose belongs to another body model.
JOINT_TOL = 1e-3
#: Spool of text rows kept in memory before spilling to a temporary file (bytes).
SPOOL_BYTES = 16 << 20

#: world (z up, facing +x) -> y-up axes: (x, y, z) -> (y, z, x).
_Y_UP = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])


def axis_matrix(up: str) -> np.ndarray:
    """(3, 3) rotation taking world coordinates to the export's axes."""
    if up not in UP_AXES:
        raise ValueError(f"up: expected one of {UP_AXES}, got {up!r}")
    return _Y_UP.copy() if up == "y" else np.eye(3)


# ---- angles ------------------------------------------------------------------------------
def local_rotations(body, T_world_part: np.ndarray) -> np.ndarray:
    """(P, 4, 4) -> (P, 3, 3) ``R_parent_part`` (the root: ``R_world_part``)."""
    return pose_from_world(body, T_world_part).R_local


class EulerUnwrapper:
    """Makes Euler angle sequences continuous over time.

    Of the two Euler solutions of a rotation (``(a, b, c)`` and
    ``(a + pi, pi - b, c + pi)`` for distinct axes) and their ``2 pi`` shifts,
    picks the one closest to the previous frame's angles.
    """

    def __init__(self):
        self.prev: np.ndarray | None = None

    def __call__(self, angles: np.ndarray) -> np.ndarray:
        """(..., 3) angles (rad) -> the continuous equivalent (rad)."""
        a = np.asarray(angles, float)
        if self.prev is None:
            self.prev = a.copy()
            return a
        alt = np.stack([a[..., 0] + np.pi, np.pi - a[..., 1], a[..., 2] + np.pi], axis=-1)
        best = []
        for cand in (a, alt):
            c = cand + 2 * np.pi * np.round((self.prev - cand) / (2 * np.pi))
            best.append(c)
        d0 = np.abs(best[0] - self.prev).sum(axis=-1, keepdims=True)
        d1 = np.abs(best[1] - self.prev).sum(axis=-1, keepdims=True)
        out = np.where(d1 < d0, best[1], best[0])
        self.prev = out
        return out


def euler_angles(R: np.ndarray, order: str) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 3) intrinsic Euler angles (rad), ``R = R_o0 R_o1 R_o2``."""
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, float)
    rot = Rotation.from_matrix(R.reshape(-1, 3, 3))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gimbal lock: scipy warns, the angles stay valid
        ang = rot.as_euler(order.upper())
    return ang.reshape(R.shape[:-2] + (3,))


def joint_angles(body, T_world_part: np.ndarray, order: str = JOINT_ANGLE_ORDER) -> np.ndarray:
    """(P, 4, 4) -> (P, 3) Euler angles (rad) of each part's local rotation.

    The root's angles are its orientation in world; every other part's are its
    rotation relative to its parent (zero at rest).
    """
    return euler_angles(local_rotations(body, T_world_part), order)


# ---- streamed frames ------------------------------------------------------------------------
def iter_T(body, frames: Iterable[PoseFrame], source: str = "poses",
           fill: bool = True) -> Iterator[tuple[int, PoseFrame | None, np.ndarray | None]]:
    """Yield ``(frame index, PoseFrame or None, (P, 4, 4) or None)`` on a regular time line.

    Missing frame numbers come as ``(index, None, None)`` when ``fill``.
    InputError if frame numbers do not increase or a pose does not fit the body.
    """
    last = None
    for f in frames:
        if last is not None and f.frame <= last:
            raise InputError(f"{source}: frame {f.frame} after frame {last}: frame numbers must increase")
        T = f.T_array(body, source)
        off = float(np.abs(forward_kinematics(body, pose_from_world(body, T))[:, :3, 3] - T[:, :3, 3]).max())
        if off > JOINT_TOL:
            raise InputError(f"{source}: frame {f.frame}: the part positions do not fit the joints of body "
                             f"{body.name!r} (off by {off * 1000:.1f} mm): wrong --body?")
        if fill and last is not None:
            for k in range(last + 1, f.frame):
                yield k, None, None
        yield f.frame, f, T
        last = f.frame


@contextlib.contextmanager
def _open_out(path: str | os.PathLike, binary: bool = False) -> Iterator[IO]:
    """``-``: stdout; else a file written atomically."""
    if os.fspath(path) == "-":
        fh = sys.stdout.buffer if binary else sys.stdout
        yield fh
        fh.flush()
        return
    with atomic_open(path, "wb" if binary else "w") as fh:
        yield fh


def _need_fps(fps: float) -> float:
    fps = float(fps)
    if not np.isfinite(fps) or fps <= 0:
        raise ValueError(f"fps: expected a positive number, got {fps}")
    return fps


def _no_frames(source: str) -> InputError:
    return InputError(f"{source}: no frames to export")


# ---- BVH ---------------------------------------------------------------------------------------
def _bvh_name(name: str) -> str:
    return "_".join(name.split()) or "part"


def _children(body) -> list[list[int]]:
    ch: list[list[int]] = [[] for _ in body.parts]
    for j, p in enumerate(body.parent_index):
        if p >= 0:
            ch[p].append(j)
    return ch


def bvh_joint_order(body) -> list[int]:
    """Part indices in BVH hierarchy (depth-first) order, the order of the channels."""
    ch = _children(body)
    root = int(np.flatnonzero(body.parent_index < 0)[0])
    out, stack = [], [root]
    while stack:
        j = stack.pop()
        out.append(j)
        stack.extend(reversed(ch[j]))
    return out


def end_site(body, j: int) -> np.ndarray:
    """(3,) End Site of leaf part ``j`` in its frame: its marker farthest from the joint
    (head top, hand, foot), else its farthest mesh vertex."""
    part = body.parts[j]
    pts = [np.asarray(p, float) for p in part.markers.values()]
    if not pts:
        pts = list(np.asarray(part.vertices, float))
    pts = np.array(pts).reshape(-1, 3)
    return pts[int(np.argmax(np.linalg.norm(pts, axis=1)))]


def bvh_hierarchy(body, up: str = "y", units: str = DEFAULT_BVH_UNITS, order: str = DEFAULT_BVH_ORDER) -> str:
    """The HIERARCHY section of a BVH file for ``body``."""
    C = axis_matrix(up)
    s = UNITS[units]
    rot = " ".join(f"{ax.upper()}rotation" for ax in order)
    ch = _children(body)
    lines = ["HIERARCHY"]

    def vec(v) -> str:
        return " ".join(f"{x:.6f}" for x in (C @ np.asarray(v, float)) * s + 0.0)

    def emit(j: int, depth: int) -> None:
        ind = "  " * depth
        part = body.parts[j]
        root = body.parent_index[j] < 0
        lines.append(f"{ind}{'ROOT' if root else 'JOINT'} {_bvh_name(part.name)}")
        lines.append(f"{ind}{{")
        lines.append(f"{ind}  OFFSET {vec(np.zeros(3) if root else part.joint)}")
        if root:
            lines.append(f"{ind}  CHANNELS 6 Xposition Yposition Zposition {rot}")
        else:
            lines.append(f"{ind}  CHANNELS 3 {rot}")
        for c in ch[j]:
            emit(c, depth + 1)
        if not ch[j]:
            lines.append(f"{ind}  End Site")
            lines.append(f"{ind}  {{")
            lines.append(f"{ind}    OFFSET {vec(end_site(body, j))}")
            lines.append(f"{ind}  }}")
        lines.append(f"{ind}}}")

    emit(bvh_joint_order(body)[0], 0)
    return "\n".join(lines) + "\n"


class _BvhMotion:
    """One BVH motion line per pose (continuous Euler angles)."""

    def __init__(self, body, up: str, units: str, order: str):
        if order not in BVH_ORDERS:
            raise ValueError(f"order: expected one of {BVH_ORDERS}, got {order!r}")
        if units not in UNITS:
            raise ValueError(f"units: expected one of {tuple(UNITS)}, got {units!r}")
        self.body = body
        self.C = axis_matrix(up)
        self.scale = UNITS[units]
        self.order = order
        self.joints = bvh_joint_order(body)
        self.root = self.joints[0]
        self.unwrap = EulerUnwrapper()

    def line(self, T_world_part: np.ndarray) -> str:
        C = self.C
        R = local_rotations(self.body, T_world_part)[self.joints]
        R_bvh = C @ R @ C.T
        ang = np.degrees(self.unwrap(euler_angles(R_bvh, self.order)))
        pos = C @ T_world_part[self.root, :3, 3] * self.scale
        vals = np.concatenate([pos, ang.ravel()]) + 0.0
        return " ".join(f"{v:.6f}" for v in vals)


def write_bvh(path: str | os.PathLike, body, frames: Iterable[PoseFrame], fps: float, up: str = "y",
              units: str = DEFAULT_BVH_UNITS, order: str = DEFAULT_BVH_ORDER, source: str = "poses") -> int:
    """Write a BVH file; returns the number of motion frames.

    See the module docstring for the hierarchy and conventions. A missing frame
    number repeats the previous pose.
    """
    fps = _need_fps(fps)
    motion = _BvhMotion(body, up, units, order)
    n = 0
    n_bad = 0
    with tempfile.SpooledTemporaryFile(SPOOL_BYTES, mode="w+", encoding="utf-8") as spool:
        prev = None
        for _, f, T in iter_T(body, frames, source):
            if T is None:
                T = prev
            elif not f.ok:
                n_bad += 1
            spool.write(motion.line(T) + "\n")
            prev = T
            n += 1
        if n == 0:
            raise _no_frames(source)
        spool.seek(0)
        with _open_out(path) as fh:
            fh.write(bvh_hierarchy(body, up, units, order))
            fh.write(f"MOTION\nFrames: {n}\nFrame Time: {1.0 / fps:.8f}\n")
            shutil.copyfileobj(spool, fh)
    if n_bad:
        log.info("%s: %d frames whose status is not ok written as tracked", source, n_bad)
    return n


# ---- markers: TRC and C3D ------------------------------------------------------------------------
def _marker_rows(body, frames, C, scale, source) -> Iterator[tuple[int, np.ndarray | None]]:
    """(frame, (M, 3) markers in export axes and units, or None for a gap)."""
    for k, f, T in iter_T(body, frames, source):
        if T is None or not f.ok:
            yield k, None
            continue
        _, pts = markers_world(body, T)
        yield k, pts @ C.T * scale


def marker_names(body) -> list[str]:
    return [m for m, _, _ in body.marker_list]


def write_trc(path: str | os.PathLike, body, frames: Iterable[PoseFrame], fps: float, up: str = "z",
              units: str = "mm", source: str = "poses") -> int:
    """Write the body's markers as a TRC file (OpenSim / Motion Analysis); returns the frame count.

    Tab-separated; ``Frame#`` is the pose frame + 1 (TRC counts from 1),
    ``Time`` is ``frame / fps``; a gap leaves the marker's three fields empty.
    """
    fps = _need_fps(fps)
    if units not in UNITS:
        raise ValueError(f"units: expected one of {tuple(UNITS)}, got {units!r}")
    names = marker_names(body)
    if not names:
        raise InputError(f"body {body.name!r} has no markers to export")
    C = axis_matrix(up)
    n = 0
    first = None
    gaps = 0
    with tempfile.SpooledTemporaryFile(SPOOL_BYTES, mode="w+", encoding="utf-8", newline="") as spool:
        for k, pts in _marker_rows(body, frames, C, UNITS[units], source):
            first = k if first is None else first
            if pts is None:
                gaps += 1
                fields = [""] * (3 * len(names))
            else:
                fields = [f"{v:.4f}" for v in pts.ravel() + 0.0]
            spool.write("\t".join([str(k + 1), f"{k / fps:.6f}"] + fields) + "\n")
            n += 1
        if n == 0:
            raise _no_frames(source)
        spool.seek(0)
        fname = "-" if os.fspath(path) == "-" else os.path.basename(os.fspath(path))
        with _open_out(path) as fh:
            fh.write(f"PathFileType\t4\t(X/Y/Z)\t{fname}\n")
            fh.write("DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\t"
                     "OrigDataStartFrame\tOrigNumFrames\n")
            fh.write(f"{fps:g}\t{fps:g}\t{n}\t{len(names)}\t{units}\t{fps:g}\t{first + 1}\t{n}\n")
            fh.write("\t".join(["Frame#", "Time"] + [x for m in names for x in (m, "", "")]) + "\n")
            fh.write("\t".join(["", ""] + [f"{a}{i + 1}" for i in range(len(names)) for a in "XYZ"]) + "\n")
            fh.write("\n")
            shutil.copyfileobj(spool, fh)
    if gaps:
        log.info("%s: %d of %d frames written as gaps (missing or not ok)", source, gaps, n)
    return n


def write_c3d(path: str | os.PathLike, body, frames: Iterable[PoseFrame], fps: float, up: str = "z",
              source: str = "poses") -> int:
    """Write the body's markers as a C3D file (float points, mm); returns the frame count.

    The C3D first frame is the pose frame + 1; a gap is an invalid point
    (residual -1). ``POINT:X_SCREEN``/``Y_SCREEN`` state the axes.
    """
    import c3d

    fps = _need_fps(fps)
    names = marker_names(body)
    if not names:
        raise InputError(f"body {body.name!r} has no markers to export")
    C = axis_matrix(up)
    writer = c3d.Writer(point_rate=fps, analog_rate=0.0, point_scale=-1.0, point_units="mm  ")
    writer.set_point_labels(names)
    writer.set_screen_axis("+X", "+Z" if up == "z" else "+Y")
    no_analog = np.zeros((0, 0), np.float32)
    n = 0
    first = None
    for k, pts in _marker_rows(body, frames, C, UNITS["mm"], source):
        first = k if first is None else first
        p = np.zeros((len(names), 5), np.float32)
        if pts is None:
            p[:, 3] = -1.0
        else:
            p[:, :3] = pts
        writer.add_frames([(p, no_analog)])
        n += 1
    if n == 0:
        raise _no_frames(source)
    writer.set_start_frame(first + 1)
    buf = io.BytesIO()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # c3d warns that there is no analog data
            writer.write(buf)
    except (ValueError, RuntimeError) as exc:
        raise OutputError(f"{path}: cannot write C3D: {exc}") from None
    with _open_out(path, binary=True) as fh:
        fh.write(buf.getvalue())
    return n


# ---- CSV --------------------------------------------------------------------------------------
def csv_header(body) -> list[str]:
    """Columns: frame, time, status, then per part world position (m) and joint angles (deg)."""
    cols = ["frame", "time", "status"]
    for name in body.names:
        cols += [f"{name}_x_m", f"{name}_y_m", f"{name}_z_m"]
        cols += [f"{name}_r{a}_deg" for a in JOINT_ANGLE_ORDER]
    return cols


def write_csv(path: str | os.PathLike, body, frames: Iterable[PoseFrame], fps: float | None = None,
              source: str = "poses") -> int:
    """Write per frame, per part the world position of the part frame (the joint
    centre, m, world axes) and the joint angles (intrinsic XYZ Euler angles of the
    rotation relative to the parent, degrees, continuous over time; the root:
    orientation in world). One row per frame of the pose file, with its status.
    ``time`` is ``frame / fps`` when ``fps`` is given, else the pose's own time.
    """
    unwrap = EulerUnwrapper()
    n = 0
    with _open_out(path) as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(csv_header(body))
        for k, f, T in iter_T(body, frames, source, fill=False):
            ang = np.degrees(unwrap(joint_angles(body, T)))
            row: list = [k, f"{(k / fps) if fps else f.time:.6f}", f.status]
            for j in range(len(body.parts)):
                row += [f"{v:.6f}" for v in T[j, :3, 3] + 0.0]
                row += [f"{v:.4f}" for v in ang[j] + 0.0]
            w.writerow(row)
            n += 1
        if n == 0:
            raise _no_frames(source)
    return n


def export(fmt: str, path: str | os.PathLike, body, frames: Iterable[PoseFrame], fps: float,
           up: str | None = None, units: str | None = None, order: str = DEFAULT_BVH_ORDER,
           source: str = "poses") -> int:
    """Dispatch to the writer of ``fmt`` (one of :data:`FORMATS`); returns the frame count."""
    if fmt not in FORMATS:
        raise ValueError(f"format: expected one of {FORMATS}, got {fmt!r}")
    up = up or DEFAULT_UP[fmt]
    if fmt == "bvh":
        return write_bvh(path, body, frames, fps, up=up, units=units or DEFAULT_BVH_UNITS, order=order,
                         source=source)
    if fmt == "trc":
        return write_trc(path, body, frames, fps, up=up, units=units or "mm", source=source)
    if fmt == "c3d":
        return write_c3d(path, body, frames, fps, up=up, source=source)
    return write_csv(path, body, frames, fps, source=source)


def peek_fps(frames: Iterable[PoseFrame]) -> tuple[float | None, Iterator[PoseFrame]]:
    """The frame rate implied by the first two frames' ``frame`` and ``time``
    (None if there are fewer or their times do not increase), and an iterator
    over all frames (streaming: only two frames are read ahead)."""
    it = iter(frames)
    head = []
    for f in it:
        head.append(f)
        if len(head) == 2:
            break
    fps = None
    if len(head) == 2:
        df = head[1].frame - head[0].frame
        dt = head[1].time - head[0].time
        if df > 0 and dt > 0:
            fps = df / dt

    def chain() -> Iterator[PoseFrame]:
        yield from head
        yield from it

    return fps, chain()
