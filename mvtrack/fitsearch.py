"""A start for the fit from the silhouettes alone: where the subject stands, which way it faces.

:func:`locate_on_floor` places the subject at the point nearest to every view's
silhouette-centroid ray; :func:`search_heading` tries headings with quick
coarse fits and keeps the best. It builds on :func:`mvtrack.fitinit.fit_pose`,
which it imports when it runs (fit-init is the higher module).
"""

from __future__ import annotations

import logging
from typing import Sequence

import cv2
import numpy as np

from .body import Body
from .camera import Camera
from .errors import TrackingError
from .fitlevels import downscale_mask
from .fitrender import _make_renderer
from .imageops import level_camera
from .jointprior import joint_prior
from .kinematics import Pose, forward_kinematics

log = logging.getLogger(__name__)

# ---- tuning constants ---------------------------------------------------------
#: Headings (deg) tried by :func:`search_heading` when the user gives none.
HEADING_CANDIDATES = tuple(range(0, 360, 45))
#: Headings fitted again at half size after the quick coarse fit.
HEADING_FINALISTS = 3
#: Pyramid level and iterations of the quick fit that scores one heading.
HEADING_LEVEL = 2
HEADING_ITERATIONS = 6


def locate_on_floor(cameras: Sequence[Camera], masks: Sequence[np.ndarray]) -> tuple[float, float]:
    """Floor position (x, y) of the subject: the point nearest to every view's silhouette-centroid ray.

    Args:
        cameras: pinhole cameras; masks: per camera (H, W) bool foreground.

    Raises:
        TrackingError: fewer than two views show any foreground.
    """
    A = np.zeros((3, 3))
    b = np.zeros(3)
    used = 0
    for cam, m in zip(cameras, masks):
        m8 = np.asarray(m, np.uint8)
        n, lab, stats, cent = cv2.connectedComponentsWithStats(m8, connectivity=8)
        if n <= 1:
            continue
        k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        u, v = cent[k]
        d = cam.R_world_cam @ np.linalg.solve(cam.K, np.array([u, v, 1.0]))
        d /= np.linalg.norm(d)
        M = np.eye(3) - np.outer(d, d)
        A += M
        b += M @ cam.t_world_cam
        used += 1
    if used < 2:
        raise TrackingError(f"the subject is seen in {used} view(s): cannot place it (give --at x,y)")
    p = np.linalg.lstsq(A, b, rcond=None)[0]
    return float(p[0]), float(p[1])


def search_heading(cameras: Sequence[Camera], body: Body, masks: Sequence[np.ndarray],
                   pose_for_heading, headings: Sequence[float] = HEADING_CANDIDATES,
                   views: Sequence[np.ndarray] | None = None) -> tuple[float, Pose]:
    """Try each heading with a quick coarse fit; return the best start (deg) and its fitted pose.

    ``pose_for_heading(deg) -> Pose`` builds the guess for one heading. Every
    heading gets a quick fit at the coarsest level, scored by the silhouette
    XOR; the best :data:`HEADING_FINALISTS` are fitted again at half size and
    scored there (XOR plus the joint prior). Front and back of a body look
    alike in silhouettes (the feet and the bends of knees and elbows decide), so
    a searched heading may come out turned by half a turn: check the overlays
    or give the heading.
    """
    from .fitinit import FitOptions, fit_pose

    quick = FitOptions(levels=(HEADING_LEVEL,), schedule=(("torso", "all"),),
                       iterations={"torso": HEADING_ITERATIONS, "all": HEADING_ITERATIONS},
                       robust_scale_px=3.0, group_weights=False)
    deeper = FitOptions(levels=(HEADING_LEVEL, HEADING_LEVEL - 1), schedule=(("all",), ("search", "all")),
                        iterations={"all": HEADING_ITERATIONS, "search": 1})

    def xor(pose, level):
        lcams = [level_camera(c, level) for c in cameras]
        rend = _make_renderer(body, lcams)
        T = forward_kinematics(body, pose)
        return sum(int(np.count_nonzero((rend.render(T, i)[0] > 0) ^ downscale_mask(m, level)))
                   for i, m in enumerate(masks))

    first = []
    for h in headings:
        res = fit_pose(cameras, body, masks, pose_for_heading(float(h)), quick)
        first.append((xor(res.pose, HEADING_LEVEL), float(h), res.pose))
        log.debug("fit-init: heading %5.1f deg: xor %d px at level %d", h, first[-1][0], HEADING_LEVEL)
    first.sort(key=lambda x: x[0])
    best = None
    for _, h, pose in first[:HEADING_FINALISTS]:
        res = fit_pose(cameras, body, masks, pose, deeper, views=views)
        score = xor(res.pose, HEADING_LEVEL - 1) + joint_prior(body, res.pose)[0]
        log.debug("fit-init: heading %5.1f deg: score %.1f at level %d", h, score, HEADING_LEVEL - 1)
        if best is None or score < best[0]:
            best = (score, h, res.pose)
    return best[1], best[2]
