"""Plots of tracked poses: joint angles over time per part and, with a ground truth, the error.

matplotlib is imported inside the functions and used through its object API
(``Figure``, rendered by Agg): no pyplot state, no display needed.
"""

from __future__ import annotations

import io
import logging
import os
from dataclasses import dataclass
from typing import Iterable

import numpy as np

from .errors import InputError, OutputError
from .export import EulerUnwrapper, JOINT_ANGLE_ORDER, iter_T, joint_angles
from .fileio import atomic_tmp_path, commit_tmp
from .posefile import PoseFrame

log = logging.getLogger(__name__)

DEFAULT_SIZE = (1600, 1200)
DPI = 100
#: Colours of the rx, ry, rz curves.
AXIS_COLORS = ("tab:red", "tab:green", "tab:blue")
#: Shade of frames whose status is not ok.
BAD_SHADE = dict(color="tab:red", alpha=0.12, lw=0)


@dataclass(frozen=True)
class PoseSeries:
    """Poses of a file as arrays over its frames.

    Attributes:
        frames: (N,) frame numbers.
        times: (N,) seconds.
        ok: (N,) bool, status == ok.
        angles: (N, P, 3) joint angles in degrees (see :func:`mvtrack.export.joint_angles`),
            continuous over time.
        T: (N, P, 4, 4) part poses.
    """

    frames: np.ndarray
    times: np.ndarray
    ok: np.ndarray
    angles: np.ndarray
    T: np.ndarray


def pose_series(body, frames: Iterable[PoseFrame], fps: float | None = None, source: str = "poses") -> PoseSeries:
    """Read streamed frames into a :class:`PoseSeries` (time = frame / fps, else the poses' time)."""
    fr, tm, ok, ang, Ts = [], [], [], [], []
    unwrap = EulerUnwrapper()
    for k, f, T in iter_T(body, frames, source, fill=False):
        fr.append(k)
        tm.append(k / fps if fps else f.time)
        ok.append(f.ok)
        ang.append(np.degrees(unwrap(joint_angles(body, T))))
        Ts.append(T)
    if not fr:
        raise InputError(f"{source}: no frames to plot")
    P = len(body.parts)
    return PoseSeries(np.array(fr), np.array(tm, float), np.array(ok, bool),
                      np.array(ang).reshape(-1, P, 3), np.array(Ts).reshape(-1, P, 4, 4))


def pose_errors(est: PoseSeries, truth: PoseSeries) -> dict[str, np.ndarray]:
    """Per common frame: position error of each part origin (mm) and orientation error (deg).

    Returns ``frames`` (K,), ``position_mm`` (K, P), ``rotation_deg`` (K, P),
    ``ok`` (K,) of the estimate.
    """
    common, ie, it = np.intersect1d(est.frames, truth.frames, return_indices=True)
    Te, Tt = est.T[ie], truth.T[it]
    pos = np.linalg.norm(Te[:, :, :3, 3] - Tt[:, :, :3, 3], axis=-1) * 1000.0
    rel = np.einsum("kpji,kpjl->kpil", Te[:, :, :3, :3], Tt[:, :, :3, :3])
    from scipy.spatial.transform import Rotation

    rot = np.degrees(Rotation.from_matrix(rel.reshape(-1, 3, 3)).magnitude()).reshape(pos.shape) \
        if len(common) else np.zeros(pos.shape)
    return {"frames": common, "position_mm": pos, "rotation_deg": rot, "ok": est.ok[ie],
            "times": est.times[ie]}


def _shade_bad(ax, times: np.ndarray, ok: np.ndarray) -> None:
    if ok.all() or len(times) == 0:
        return
    dt = np.median(np.diff(times)) if len(times) > 1 else 1.0
    bad = ~ok
    start = None
    for i, b in enumerate(np.append(bad, False)):
        if b and start is None:
            start = i
        elif not b and start is not None:
            ax.axvspan(times[start] - dt / 2, times[i - 1] + dt / 2, **BAD_SHADE)
            start = None


def plot_poses(body, frames: Iterable[PoseFrame], path: str | os.PathLike,
               truth: Iterable[PoseFrame] | None = None, size: tuple[int, int] = DEFAULT_SIZE,
               fps: float | None = None, source: str = "poses", truth_source: str = "truth") -> dict:
    """Write a PNG of the joint angles over time, one panel per part (truth dashed),
    and with ``truth`` a row with the position and orientation errors over time.
    Frames that are not ok are shaded. ``size`` is (width, height) in pixels.

    Returns a summary: ``frames`` and, with truth, ``mean_position_mm``,
    ``mean_rotation_deg``.
    """
    from matplotlib.figure import Figure

    w, h = int(size[0]), int(size[1])
    if w < 200 or h < 200:
        raise ValueError(f"size: expected at least 200x200 pixels, got {w}x{h}")
    est = pose_series(body, frames, fps, source)
    tru = pose_series(body, truth, fps, truth_source) if truth is not None else None
    P = len(body.parts)
    cols = int(np.ceil(np.sqrt(P * w / h)))
    rows = int(np.ceil(P / cols))
    fig = Figure(figsize=(w / DPI, h / DPI), dpi=DPI)
    extra = 1 if tru is not None else 0
    gs = fig.add_gridspec(rows + extra, 2 * cols, height_ratios=[1.0] * rows + [1.2] * extra)
    xlabel = "time (s)"
    summary: dict = {"frames": int(len(est.frames))}
    for j, part in enumerate(body.parts):
        ax = fig.add_subplot(gs[j // cols, 2 * (j % cols):2 * (j % cols) + 2])
        _shade_bad(ax, est.times, est.ok)
        for a in range(3):
            ax.plot(est.times, est.angles[:, j, a], color=AXIS_COLORS[a], lw=1.0,
                    label=f"r{JOINT_ANGLE_ORDER[a]}")
            if tru is not None:
                ax.plot(tru.times, tru.angles[:, j, a], color=AXIS_COLORS[a], lw=0.8, ls="--")
        ax.set_title(part.name + (" (world)" if body.parent_index[j] < 0 else ""), fontsize=9)
        ax.tick_params(labelsize=7)
        ax.grid(True, lw=0.3)
        if j % cols == 0:
            ax.set_ylabel("deg", fontsize=8)
        if j == 0:
            ax.legend(fontsize=7, loc="best", title="truth dashed" if tru is not None else None,
                      title_fontsize=7)
    if tru is not None:
        err = pose_errors(est, tru)
        if len(err["frames"]) == 0:
            raise InputError(f"{truth_source}: no frame in common with {source}")
        for k, (key, label) in enumerate((("position_mm", "position error (mm)"),
                                          ("rotation_deg", "orientation error (deg)"))):
            ax = fig.add_subplot(gs[rows, k * cols:(k + 1) * cols])
            _shade_bad(ax, err["times"], err["ok"])
            e = err[key]
            ax.plot(err["times"], e.mean(axis=1), color="black", lw=1.2, label="mean over parts")
            ax.plot(err["times"], e.max(axis=1), color="tab:orange", lw=0.8, label="max over parts")
            ax.set_title(label, fontsize=9)
            ax.set_xlabel(xlabel, fontsize=8)
            ax.tick_params(labelsize=7)
            ax.grid(True, lw=0.3)
            ax.set_ylim(bottom=0)
            ax.legend(fontsize=7, loc="upper left")
        summary["mean_position_mm"] = float(err["position_mm"].mean())
        summary["mean_rotation_deg"] = float(err["rotation_deg"].mean())
    fig.suptitle(f"joint angles ({JOINT_ANGLE_ORDER.upper()} Euler, parent frame) of {source}"
                 + (f" vs {truth_source}" if tru is not None else ""), fontsize=10)
    fig.subplots_adjust(left=0.05, right=0.99, top=0.93, bottom=0.06, hspace=0.55, wspace=0.5)
    _save(fig, path)
    return summary


def _save(fig, path) -> None:
    if os.fspath(path) == "-":
        import sys

        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=DPI)
        sys.stdout.buffer.write(buf.getvalue())
        sys.stdout.buffer.flush()
        return
    tmp = atomic_tmp_path(path, suffix=".png")
    try:
        fig.savefig(tmp, format="png", dpi=DPI)
    except OSError as exc:
        os.unlink(tmp)
        raise OutputError(f"{path}: cannot write plot: {exc.strerror}") from None
    except BaseException:
        os.unlink(tmp)
        raise
    commit_tmp(tmp, path)
