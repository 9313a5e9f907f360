"""Overlays (the paper's Fig. 3) and the printed per-camera table of a calibration result.

:func:`overlays` draws, per camera, the detected corners or measured edges with
the board or object projected before and after the joint refinement;
:func:`report_table` is the text ``mvtrack calibrate`` prints. OpenCV is
imported where it is used.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Sequence

import numpy as np

from .calibobject import _visible_facets
from .camera import Camera, project_cam
from .targets import ObjectTarget, Target

if TYPE_CHECKING:
    from .boards import Detection
    from .calibrate import CalibrationResult

# ---- overlays (the paper's Fig. 3) ---------------------------------------------------
#: Overlay colours (BGR): detected corners / measured edges, projected model, world axes.
OVERLAY_DETECTED = (0, 200, 0)
OVERLAY_MODEL = (0, 0, 255)
OVERLAY_AXES = ((0, 0, 230), (0, 200, 0), (230, 80, 0))


def _draw_label(img: np.ndarray, text: str) -> None:
    import cv2

    cv2.putText(img, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)


def _draw_axes(img: np.ndarray, cam: Camera, length: float) -> None:
    import cv2

    P = np.array([[0, 0, 0], [length, 0, 0], [0, length, 0], [0, 0, length]], float)
    p_cam = cam.world_to_cam(P)
    if np.any(p_cam[:, 2] <= 0.05):
        return
    uv = project_cam(cam.K, cam.dist, p_cam)
    o = tuple(int(round(v)) for v in uv[0])
    for k in range(3):
        cv2.line(img, o, tuple(int(round(v)) for v in uv[k + 1]), OVERLAY_AXES[k], 2, cv2.LINE_AA)


def _draw_polyline(img: np.ndarray, cam: Camera, P: np.ndarray, colour) -> None:
    import cv2

    p_cam = cam.world_to_cam(P)
    if np.any(p_cam[:, 2] <= 0.05):
        return
    uv = project_cam(cam.K, cam.dist, p_cam)
    cv2.polylines(img, [np.round(uv * 4).astype(np.int32)], False, colour, 1, cv2.LINE_AA, shift=2)


def board_overlay(image: np.ndarray, cam: Camera, det: Detection, T_world_board: np.ndarray,
                  target: Target, label: str) -> np.ndarray:
    """One view with the detected corners (green circles) and the projected board (red grid)."""
    import cv2

    img = image.copy()
    pts = target.points()
    cols, rows = target.inner_corners
    grid = pts.reshape(rows, cols, 3)
    for r in range(rows):
        _draw_polyline(img, cam, (T_world_board[:3, :3] @ grid[r].T).T + T_world_board[:3, 3], OVERLAY_MODEL)
    for c in range(cols):
        _draw_polyline(img, cam, (T_world_board[:3, :3] @ grid[:, c].T).T + T_world_board[:3, 3],
                       OVERLAY_MODEL)
    for p in det.uv:
        cv2.circle(img, (int(round(p[0] * 4)), int(round(p[1] * 4))), 12, OVERLAY_DETECTED, 1,
                   cv2.LINE_AA, shift=2)
    _draw_axes(img, cam, 3 * target.square)
    _draw_label(img, label)
    return img


def object_overlay(image: np.ndarray, cam: Camera, target: ObjectTarget, label: str,
                   measured: np.ndarray | None = None) -> np.ndarray:
    """One view with the object's visible ridges projected (red) and measured edge points (green)."""
    import cv2

    img = image.copy()
    vis = _visible_facets(target, cam.T_cam_world)
    V = np.asarray(target.vertices)
    for (a, b), (fa, fb) in zip(target.edges, target.edge_facets):
        if (fa >= 0 and vis[fa]) or (fb >= 0 and vis[fb]):
            t = np.linspace(0, 1, 20)[:, None]
            _draw_polyline(img, cam, V[a] * (1 - t) + V[b] * t, OVERLAY_MODEL)
    if measured is not None:
        for p in measured:
            cv2.circle(img, (int(round(p[0] * 4)), int(round(p[1] * 4))), 4, OVERLAY_DETECTED, -1,
                       cv2.LINE_AA, shift=2)
    _draw_axes(img, cam, 0.3 * target.size())
    _draw_label(img, label)
    return img


def overlays(result: CalibrationResult, images: Sequence[dict[int, np.ndarray]]) -> dict[str, np.ndarray]:
    """Camera name -> before | after image side by side (the paper's Fig. 3).

    ``images``: per camera, frame index -> (H, W, 3) view (e.g.
    :attr:`BoardCollector.images`, or the object frame). Boards: the frame
    with the most corners among those kept; "before" projects the board with
    the estimate ahead of the joint refinement, "after" with the result.
    """
    out = {}
    for c, (cam0, cam1) in enumerate(zip(result.initial_rig.cameras, result.rig.cameras)):
        have = images[c] if c < len(images) else {}
        rep = result.reports[c]
        before_txt = "before" if rep.rms_before_px is None else f"before: {rep.rms_before_px:.3f} px"
        after_txt = f"after: {rep.rms_px:.3f} px RMS"
        if isinstance(result.target, ObjectTarget):
            if not have:
                continue
            img = have[min(have)]
            meas = result.edges.get(cam1.name, (None, None))[1]
            out[cam1.name] = np.hstack([
                object_overlay(img, cam0, result.target, f"{cam1.name} {before_txt}"),
                object_overlay(img, cam1, result.target, f"{cam1.name} {after_txt}", meas)])
            continue
        dets = [d for d in result.detections if d.camera == c and d.frame in have
                and d.frame in result.T_world_board]
        if not dets:
            continue
        det = max(dets, key=lambda d: (len(d.ids), -d.frame))
        img = have[det.frame]
        T_wb = result.T_world_board[det.frame]
        out[cam1.name] = np.hstack([
            board_overlay(img, cam0, det, T_wb, result.target, f"{cam1.name} frame {det.frame} {before_txt}"),
            board_overlay(img, cam1, det, T_wb, result.target, f"{cam1.name} frame {det.frame} {after_txt}")])
    return out


# ---- reports ------------------------------------------------------------------------
def report_table(result: CalibrationResult) -> str:
    """The per-camera table printed by ``mvtrack calibrate`` (fixed-width text)."""
    w = result.world
    if w["kind"] == "object":
        head = f"world: the object frame ({result.target.describe()}), frame {w['frame']}"
    elif w["floor"]:
        head = (f"world: board on the floor in frame {w['frame']} (seen by {w['camera']}), "
                "origin at its first inner corner, z up")
    else:
        head = (f"world: board frame in frame {w['frame']} (seen by {w['camera']}), "
                "origin at its first inner corner")
    if result.distortion is not None:
        head += f"; lens distortion estimated: {result.distortion}"
    lines = [head,
             f"{'camera':<10} {'frames':>6} {'points':>7} {'rms px':>8} {'max px':>8} {'fx':>9} "
             f"{'fy':>9}  {'centre x y z (m)':<26} origin (u, v)"]
    for r in result.reports:
        centre = " ".join(f"{v:+.3f}" for v in r.centre)
        origin = "not in view" if r.origin_px is None else f"({r.origin_px[0]:.1f}, {r.origin_px[1]:.1f})"
        lines.append(f"{r.name:<10} {r.frames_used:>6d} {r.points:>7d} {r.rms_px:>8.3f} {r.max_px:>8.3f} "
                     f"{r.fx:>9.2f} {r.fy:>9.2f}  {centre:<26} {origin}")
    rej = {k: v for k, v in result.rejected.items() if v}
    if rej:
        lines.append("rejected views: " + ", ".join(f"{k} {v}" for k, v in rej.items()))
    return "\n".join(lines)
