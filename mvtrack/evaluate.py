"""Accuracy of a tracking result against ground truth (pure computation; no I/O).

Errors per frame: the 3D distance (mm) of every joint centre (the origin of
each part frame) and of every distal marker (a body marker away from its
part's joint, e.g. hands, feet, head top), and the rotation angle (deg)
between estimated and true ``R_world_part`` of every part, split into its
*swing* (the angle between the estimated and true part z axes: the bone's
direction, as every part frame is parallel to the world's, z up, in the upright
rest pose of CONVENTIONS.md) and its *twist* (the rotation about that axis that
remains: a forearm's pronation, the head's turn). Joint centres and the distal
markers of a limb lie on its axis, so its twist shows in the angles only. A
frame is *lost* when its mean joint error exceeds ``threshold``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .body import Body
from .errors import InputError

#: Markers closer than this (m) to their part's origin are joint markers, not distal ones.
DISTAL_MIN_OFFSET = 0.01
#: Default loss threshold on the mean joint error (m).
DEFAULT_THRESHOLD = 0.1


@dataclass
class FrameErrors:
    frame: int
    status: str
    joint_mean_mm: float
    joint_max_mm: float
    marker_mean_mm: float
    marker_max_mm: float
    angle_deg: np.ndarray          # (P,)
    swing_deg: np.ndarray          # (P,) the angle between the estimated and true z axes
    twist_deg: np.ndarray          # (P,) the rotation about z that remains


@dataclass
class Evaluation:
    """Per-frame errors and their summary.

    Attributes:
        frames: per frame :class:`FrameErrors` (frames present in both files, in order).
        part_names: body part names (order of ``angle_deg``).
        marker_names: the distal markers evaluated.
        threshold_m: the loss threshold (m).
        missing: truth frames the estimate lacks (within the estimate's frame range).
    """

    frames: list
    part_names: list
    marker_names: list
    threshold_m: float
    missing: list = field(default_factory=list)

    @property
    def n(self) -> int:
        return len(self.frames)

    def _col(self, name: str) -> np.ndarray:
        return np.array([getattr(f, name) for f in self.frames], float)

    @property
    def first_lost(self) -> int | None:
        """Frame index of the first frame whose mean joint error exceeds the threshold."""
        for f in self.frames:
            if not f.joint_mean_mm <= 1e3 * self.threshold_m:
                return f.frame
        return None

    @property
    def frames_until_loss(self) -> int:
        """Frames evaluated before the first lost one (all of them if none is lost)."""
        for k, f in enumerate(self.frames):
            if not f.joint_mean_mm <= 1e3 * self.threshold_m:
                return k
        return self.n

    def summary(self) -> dict:
        jm = self._col("joint_mean_mm")
        jx = self._col("joint_max_mm")
        mm = self._col("marker_mean_mm")
        mx = self._col("marker_max_mm")
        P = len(self.part_names)
        ang = np.array([f.angle_deg for f in self.frames]).reshape(self.n, P)
        swing = np.array([f.swing_deg for f in self.frames]).reshape(self.n, P)
        twist = np.array([f.twist_deg for f in self.frames]).reshape(self.n, P)
        statuses: dict[str, int] = {}
        for f in self.frames:
            statuses[f.status] = statuses.get(f.status, 0) + 1
        return {
            "frames": self.n,
            "joint_mean_mm": float(jm.mean()) if self.n else float("nan"),
            "joint_max_mm": float(jx.max()) if self.n else float("nan"),
            "joint_worst_frame_mean_mm": float(jm.max()) if self.n else float("nan"),
            "marker_mean_mm": float(np.nanmean(mm)) if self.n and np.isfinite(mm).any() else None,
            "marker_max_mm": float(np.nanmax(mx)) if self.n and np.isfinite(mx).any() else None,
            "threshold_mm": 1e3 * self.threshold_m,
            "frames_until_loss": self.frames_until_loss,
            "first_lost_frame": self.first_lost,
            "lost_frames": int(np.sum(~(jm <= 1e3 * self.threshold_m))),
            "status_counts": statuses,
            "missing_frames": len(self.missing),
            "parts": {name: {"angle_mean_deg": float(ang[:, j].mean()) if self.n else float("nan"),
                             "angle_max_deg": float(ang[:, j].max()) if self.n else float("nan"),
                             "swing_mean_deg": float(swing[:, j].mean()) if self.n else float("nan"),
                             "twist_mean_deg": float(twist[:, j].mean()) if self.n else float("nan"),
                             "twist_max_deg": float(twist[:, j].max()) if self.n else float("nan")}
                      for j, name in enumerate(self.part_names)},
        }

    def rows(self) -> list[dict]:
        """Per-frame rows (for CSV)."""
        out = []
        for f in self.frames:
            row = {"frame": f.frame, "status": f.status, "joint_mean_mm": f.joint_mean_mm,
                   "joint_max_mm": f.joint_max_mm, "marker_mean_mm": f.marker_mean_mm,
                   "marker_max_mm": f.marker_max_mm}
            for name, a in zip(self.part_names, f.angle_deg):
                row[f"angle_{name}_deg"] = float(a)
            for name, a in zip(self.part_names, f.swing_deg):
                row[f"swing_{name}_deg"] = float(a)
            for name, a in zip(self.part_names, f.twist_deg):
                row[f"twist_{name}_deg"] = float(a)
            out.append(row)
        return out


def distal_markers(body: Body) -> list[tuple[str, int, np.ndarray]]:
    return [(m, j, p) for m, j, p in body.marker_list if np.linalg.norm(p) > DISTAL_MIN_OFFSET]


def swing_twist_deg(R_est: np.ndarray, R_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(P,) swing and (P,) twist (deg) of the error ``R_true^T R_est`` ((P, 3, 3) each) of every part.

    The error rotation, in the part's frame, is ``R_swing @ R_twist``: ``R_twist`` about the part's z
    axis, ``R_swing`` about an axis perpendicular to it. The swing is the angle between the two z
    axes (0-180); the twist is ``2 atan2(|q_z|, |q_w|)`` of the error's unit quaternion (0-180), the
    rotation about z that remains once the z axes are aligned (undefined, 0, at a swing of 180).
    """
    E = np.einsum("pji,pjk->pik", R_true, R_est)
    swing = np.degrees(np.arctan2(np.hypot(E[:, 0, 2], E[:, 1, 2]), E[:, 2, 2]))   # exact near 0 too
    # of E's unit quaternion (w, x, y, z): 2 w z = (E10 - E01) / 2 and w^2 - z^2 = (E00 + E11) / 2, so the
    # twist 2 atan2(|z|, |w|) is atan2(2 |w z|, w^2 - z^2) (exact near 0 and a half turn too)
    twist = np.degrees(np.arctan2(np.abs(E[:, 1, 0] - E[:, 0, 1]), E[:, 0, 0] + E[:, 1, 1]))
    return swing, twist


def frame_errors(body: Body, T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float, float, float, np.ndarray]:
    """(joint mean, joint max, marker mean, marker max) in mm and (P,) angle errors (deg)."""
    dj = np.linalg.norm(T_est[:, :3, 3] - T_true[:, :3, 3], axis=1) * 1e3
    dist = distal_markers(body)
    if dist:
        pe = np.array([T_est[j, :3, :3] @ p + T_est[j, :3, 3] for _, j, p in dist])
        pt = np.array([T_true[j, :3, :3] @ p + T_true[j, :3, 3] for _, j, p in dist])
        dm = np.linalg.norm(pe - pt, axis=1) * 1e3
        m_mean, m_max = float(dm.mean()), float(dm.max())
    else:
        m_mean = m_max = float("nan")
    Rr = np.einsum("pji,pjk->pik", T_est[:, :3, :3], T_true[:, :3, :3])
    c = np.clip((np.trace(Rr, axis1=1, axis2=2) - 1) * 0.5, -1.0, 1.0)
    ang = np.degrees(np.arccos(c))
    return float(dj.mean()), float(dj.max()), m_mean, m_max, ang


def evaluate(body: Body, estimate, truth, threshold: float = DEFAULT_THRESHOLD,
             source_est: str = "poses", source_truth: str = "truth") -> Evaluation:
    """Compare two sequences of :class:`~mvtrack.posefile.PoseFrame` (matched by frame index).

    Raises:
        InputError: no frame in common, or a part of the body missing.
    """
    if not threshold > 0:
        raise InputError(f"threshold: expected a positive distance in metres, got {threshold}")
    truth_by = {f.frame: f for f in truth}
    frames = []
    est_ids = []
    for f in estimate:
        est_ids.append(f.frame)
        t = truth_by.get(f.frame)
        if t is None:
            continue
        Te = f.T_array(body, source_est)
        Tt = t.T_array(body, source_truth)
        jm, jx, mm, mx, ang = frame_errors(body, Te, Tt)
        swing, twist = swing_twist_deg(Te[:, :3, :3], Tt[:, :3, :3])
        frames.append(FrameErrors(f.frame, f.status, jm, jx, mm, mx, ang, swing, twist))
    for src, ids in ((source_est, est_ids), (source_truth, truth_by)):
        if not ids:
            raise InputError(f"{src}: no complete pose line in the file")
    if not frames:
        raise InputError(f"{source_est} and {source_truth} have no frame in common "
                         f"(estimate frames {min(est_ids, default='-')}..{max(est_ids, default='-')}, "
                         f"truth frames {min(truth_by, default='-')}..{max(truth_by, default='-')})")
    lo, hi = min(est_ids), max(est_ids)
    have = set(est_ids)
    missing = [k for k in sorted(truth_by) if lo <= k <= hi and k not in have]
    return Evaluation(frames, list(body.names), [m for m, _, _ in distal_markers(body)], threshold, missing)


def format_table(ev: Evaluation) -> str:
    """The summary as plain-text tables (overall, then per part)."""
    s = ev.summary()

    def fmt(v):
        return "-" if v is None else (f"{v:.1f}" if isinstance(v, float) else str(v))

    lines = [f"frames evaluated      {s['frames']}" + (f"  ({s['missing_frames']} missing)" if s["missing_frames"] else ""),
             f"joint error (mm)      mean {fmt(s['joint_mean_mm'])}   max {fmt(s['joint_max_mm'])}   "
             f"worst frame mean {fmt(s['joint_worst_frame_mean_mm'])}",
             f"marker error (mm)     mean {fmt(s['marker_mean_mm'])}   max {fmt(s['marker_max_mm'])}   "
             f"({len(ev.marker_names)} distal markers)",
             f"lost (> {s['threshold_mm']:.0f} mm)       {s['lost_frames']} frames; frames until first loss "
             f"{s['frames_until_loss']}" + (f" (frame {s['first_lost_frame']})" if s["first_lost_frame"] is not None else ""),
             "status                " + ", ".join(f"{k} {v}" for k, v in sorted(s["status_counts"].items())),
             "",
             f"{'part':<14} {'angle mean':>11} {'angle max':>10} {'swing mean':>11} {'twist mean':>11} "
             f"{'twist max':>10}  (deg; swing: the bone's direction, twist: about it)"]
    for name, d in s["parts"].items():
        lines.append(f"{name:<14} {d['angle_mean_deg']:>11.2f} {d['angle_max_deg']:>10.2f} {d['swing_mean_deg']:>11.2f} "
                     f"{d['twist_mean_deg']:>11.2f} {d['twist_max_deg']:>10.2f}")
    return "\n".join(lines)


def plot(ev: Evaluation, path: str) -> None:
    """Error against frame (PNG), written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .fileio import atomic_tmp_path, commit_tmp

    fr = [f.frame for f in ev.frames]
    fig, ax = plt.subplots(figsize=(8, 3.5), dpi=100)
    ax.plot(fr, ev._col("joint_mean_mm"), label="joint mean")
    ax.plot(fr, ev._col("joint_max_mm"), label="joint max", alpha=0.6)
    if np.isfinite(ev._col("marker_mean_mm")).any():
        ax.plot(fr, ev._col("marker_mean_mm"), label="distal marker mean", alpha=0.8)
    ax.axhline(1e3 * ev.threshold_m, color="r", ls="--", lw=0.8, label="loss threshold")
    ax.set_xlabel("frame")
    ax.set_ylabel("3D error (mm)")
    ax.legend(loc="upper left", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    tmp = atomic_tmp_path(path)
    try:
        fig.savefig(tmp, format="png")
    finally:
        plt.close(fig)
    commit_tmp(tmp, path)
