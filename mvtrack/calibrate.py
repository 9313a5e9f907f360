"""Camera calibration from a known target: boards (chessboard, ChArUco) and polyhedral objects.

Boards (the usual multi-view procedure):

1. :func:`detect_board` finds the corners in every view, puts them into the
   target's own order (:func:`canonical_chessboard_order`: mirrored and 180°
   turned detections are fixed; boards with one odd and one even corner count
   are unambiguous, symmetric ones are resolved across views later) and
   refines them to sub-pixel accuracy.
2. :func:`select_views` keeps the views that see the board well: sharp
   (blurred views rejected), not a repeat of an accepted view, at most
   ``max_views`` per camera, preferring frames that several cameras see.
3. Intrinsics per camera (``cv2.calibrateCamera``), then extrinsics of all
   cameras in one world frame by chaining board poses through shared frames
   (:func:`chain_extrinsics`, which also resolves 180° flips of symmetric
   boards), then one joint bundle adjustment of all intrinsics, extrinsics and
   board poses over all observations (:func:`bundle_adjust`,
   ``scipy.optimize.least_squares`` with a robust loss).

The world frame is the board's frame (CONVENTIONS.md section 5) at the
reference frame: by default, of the video frames in which the most cameras
find the board, the one with the most corners found (the earliest on ties;
``reference_camera``: the first frame that camera finds it in;
``reference_frame``: a given frame). With ``floor=True`` the board lies on the
floor printed side up in the reference frame; its own z (x × y) then points
into the floor, so the world is the board frame turned 180° about its x axis:
``x_world = x_board``, ``y_world = -y_board``, ``z_world = -z_board`` (up).
That world is right-handed, z up, the floor at z = 0 and the origin at the
board's first inner corner.

Objects (the paper's section 2.3, Lowe's model-based method):
:func:`fit_object_camera` fits ``fx, fy, R, t`` of one camera from a single
frame by aligning the projected ridges of the polyhedral model with the image
edges (iteratively: project, search each edge sample along its normal for the
strongest edge, solve the point-to-line least squares, repeat with a smaller
search range). The rough start is derived from the image
(:func:`object_rough_guess`: faces found by colour, their corners matched to
the model, a DLT) or taken from the input rig. The world is the object frame.

Everything here is pure computation on arrays; reading videos and writing
files is the CLI's job (:mod:`mvtrack.cli.calibrate`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Iterable, Sequence

import numpy as np

from .camera import Camera, project_cam
from .errors import CalibrationError
from .rig import Rig
from .rotations import exp_so3, inv_T, log_so3, make_T, orthonormalize
from .targets import CharucoTarget, ChessboardTarget, ObjectTarget, Target

log = logging.getLogger(__name__)

# ---- tolerances and tuning constants ------------------------------------------------
#: Fewest accepted views per camera for its intrinsics.
MIN_VIEWS = 4
#: Views the sector-based chessboard detector is tried on before it is given up
#: for a recording in which it never found a board the classic detector missed (and the upscaled
#: search for one in which it never found a board the search at the views' size missed).
SB_TRIAL = 60
#: Views wider than this (px) are searched by the chessboard detectors in a copy reduced by the integer
#: factor that brings them to this width or below (the corners are refined at full size): measured on a
#: 4032x3024 image of noise (uniform, 20 grey levels) without a board, OpenCV's classic detector took
#: 494 s at full size and 0.02 s at a third of it, the sector-based one 1.3 and 0.15 s.
DETECT_MAX_WIDTH = 2000
#: Fewest ChArUco corners in a view for it to count (partial views allowed).
MIN_CHARUCO_CORNERS = 8
#: Boards in views narrower than this (px) are searched upscaled as well, and the corners of a board
#: found there refined there (measured, 19 such views of a 9x6 chessboard with 3-7 px squares in
#: 320x240 views: reprojection RMS against the true camera 0.21 px refined at the views' size, 0.14
#: upscaled; 0.81 -> 0.16 px for a board on the floor). ChArUco views: by the integer factor that
#: makes them at least this wide, and the search that finds more board corners counts: ArUco's marker candidates need a few
#: pixels per marker cell (measured on the simulator's former 150 mm board in 320x240 views of a 4 m
#: ring, 40 frames of 4 views: views with the board found, 8 corners or more, each next to found
#: markers, 0 at the views' size, 20 at 2x, 31 at 3x, 35 at 4x).
BOARD_UPSCALE_WIDTH = 1280
#: ... chessboards: by this factor, after both detectors missed the board at the views' size
#: (measured: the simulator's 9x6 board of 120 mm squares on the floor, seen from 2.2 m high at 4 m in
#: 320x240 views of a 5-camera ring: found in none of the 5 views at their size, in all 5 at 2x).
CHESSBOARD_UPSCALE = 2
#: A view whose sharpness is below this fraction of its camera's median is blurred.
BLUR_REL = 0.55
#: Mean corner motion (px) below which a view repeats an accepted view of that camera.
DUPLICATE_PX = 2.0
#: Most views per camera kept for calibration (the most widely seen first).
MAX_VIEWS_PER_CAMERA = 40
#: Scale (px) of the soft-L1 robust loss of the bundle adjustment and object fit.
ROBUST_SCALE_PX = 1.0
#: After a first adjustment, points off by more than max(OUTLIER_MIN_PX,
#: OUTLIER_REL x median) are dropped and the adjustment is run again.
OUTLIER_MIN_PX = 1.5
OUTLIER_REL = 8.0
#: Views whose RMS after their camera's intrinsic calibration exceeds
#: max(VIEW_RMS_MIN_PX, VIEW_RMS_REL x the camera's median view RMS) are
#: dropped before the joint adjustment (misdetections).
VIEW_RMS_MIN_PX = 0.5
VIEW_RMS_REL = 5.0
#: Corner refinement: search window half-size as a fraction of the local
#: square size (px, a low percentile over the view), kept clear of ChArUco
#: markers, clamped to [CORNER_WIN_MIN, CORNER_WIN_MAX].
CORNER_WIN_FRAC = 0.4
CORNER_WIN_MIN = 2
CORNER_WIN_MAX = 10
#: A refined corner farther than this (px) from where the homography of its neighbours on the board
#: (within CORNER_NEIGHBOURS squares) puts it is dropped, the worst first (measured: in 320x240 views
#: of a chessboard with squares of 3-4 px, OpenCV's detectors put two corners at a board's edge 2.0 and
#: 5.4 px off, out of reach of the refinement, while the others were within 0.12 px; locally, lens
#: distortion bends the grid by far less than this).
CORNER_OUTLIER_PX = 1.0
CORNER_NEIGHBOURS = 2.5
#: ... and a view where more than this fraction of the corners would go is dropped whole (the
#: detection is not to be trusted).
CORNER_MAX_DROP = 0.25
#: Gaussian smoothing (px) of the grey image before sub-pixel corner refinement.
CORNER_SMOOTH_SIGMA = 0.8
#: Convergence of least squares (relative).
LSQ_TOL = 1e-10
#: Inner LSMR solves of the trust-region steps (sparse Jacobian): tight, or
#: the ill-conditioned intrinsics make the outer iteration crawl.
LSMR_TOL = 1e-14
LSMR_MAXITER = 5000
#: Distortion models: which of [k1, k2, p1, p2, k3] are estimated.
DISTORTION_MODELS = {
    "none": (),
    "k1": (0,),
    "k1k2": (0, 1),
    "k1k2p1p2": (0, 1, 2, 3),
    "full": (0, 1, 2, 3, 4),
}
#: ``auto``: the model of these with the lowest Bayesian information criterion of the per-camera
#: intrinsic fits, summed over the rig (N ln(RSS / N) + k ln N, N residuals, k intrinsic parameters):
#: a term is estimated when the corners say it is there. Measured on the shipped sample (no lens
#: distortion, 19-21 views per camera of 320x240): k1k2p1p2 put the cameras' relative rotations
#: 0.03-0.10 deg and centres 5-7 mm off, no distortion 0.03-0.06 deg and 2-3 mm (auto picks none);
#: on the test ring's lenses (k1 -0.06 to -0.11, k2 up to 0.027) it picks k1, and on a simulated 6-camera
#: ring with k1 -0.25, k2 0.08 (`simulate --dist -0.25,0.08`) k1 too, the cameras' centres within 2-5 mm
#: and rotations within 0.2 deg of the truth (k1k2p1p2: 10-20 mm, 0.17-0.34 deg).
AUTO_DISTORTION = ("none", "k1", "k1k2", "k1k2p1p2")
DEFAULT_DISTORTION = "auto"
#: Board flip resolution: the two candidates of a symmetric board's view must
#: differ by at least this factor in pose discrepancy to be told apart.
FLIP_MARGIN = 2.0


# ---- results ------------------------------------------------------------------------
@dataclass
class Detection:
    """The target found in one view.

    Attributes:
        camera: camera index in the rig.
        frame: video frame index.
        ids: (N,) target point indices (rows of ``target.points()``).
        uv: (N, 2) pixel positions.
        sharpness: edge sharpness (about 1 / edge width in px; larger is sharper).
        ambiguous: the labelling may be the board turned by 180° (symmetric chessboards).
    """

    camera: int
    frame: int
    ids: np.ndarray
    uv: np.ndarray
    sharpness: float = 1.0
    ambiguous: bool = False


@dataclass
class CalibrationOptions:
    """Knobs of :func:`calibrate_boards` and :func:`calibrate_object`.

    Attributes:
        distortion: a key of :data:`DISTORTION_MODELS`, or ``auto`` (:data:`AUTO_DISTORTION`).
        reference_frame: video frame whose board pose defines the world.
        reference_camera: name of the camera whose first view of the board defines the world.
        floor: the reference board lies on the floor (world z up, see the module doc).
        max_views: most views per camera.
        fix_intrinsics: keep the input rig's K and dist (it must have them).
        min_views: fewest views per camera.
    """

    distortion: str = DEFAULT_DISTORTION
    reference_frame: int | None = None
    reference_camera: str | None = None
    floor: bool = False
    max_views: int = MAX_VIEWS_PER_CAMERA
    fix_intrinsics: bool = False
    min_views: int = MIN_VIEWS


@dataclass
class CameraReport:
    """Per-camera summary: reprojection error, views used, where the world origin is."""

    name: str
    frames_used: int
    points: int
    rms_px: float
    max_px: float
    fx: float
    fy: float
    centre: tuple[float, float, float]
    origin_px: tuple[float, float] | None
    rms_before_px: float | None = None

    def to_dict(self) -> dict:
        def num(v):
            return None if v is None or not np.isfinite(v) else float(v)

        return {"camera": self.name, "frames_used": self.frames_used, "points": self.points,
                "rms_px": num(self.rms_px), "max_px": num(self.max_px), "fx": self.fx, "fy": self.fy,
                "centre": list(self.centre),
                "origin_px": None if self.origin_px is None else list(self.origin_px),
                "rms_before_px": num(self.rms_before_px)}


@dataclass
class CalibrationResult:
    """What a calibration produced.

    Attributes:
        rig: the calibrated rig.
        initial_rig: the estimate before the joint refinement ("before" overlays).
        reports: one :class:`CameraReport` per camera, rig order.
        world: how the world frame was defined (``kind``, ``frame``, ``camera``, ``floor``).
        T_world_board: frame index -> (4, 4) board pose (boards) / object pose (objects).
        detections: the observations used, after flips were resolved.
        rejected: counts of rejected views by reason.
        target: the target.
        edges: object method only: per camera the measured edge points and model
            points, for overlays.
    """

    rig: Rig
    initial_rig: Rig
    reports: list[CameraReport]
    world: dict
    T_world_board: dict[int, np.ndarray]
    detections: list[Detection]
    rejected: dict[str, int]
    target: Target
    edges: dict = field(default_factory=dict)
    distortion: str | None = None

    def to_dict(self) -> dict:
        out = {"target": self.target.describe(), "world": self.world}
        if self.distortion is not None:
            out["distortion"] = self.distortion
        return {**out, "rejected_views": self.rejected, "cameras": [r.to_dict() for r in self.reports]}


# ---- small vector helpers -----------------------------------------------------------
def rotvec_to_matrix(r: np.ndarray) -> np.ndarray:
    """(N, 3) rotation vectors -> (N, 3, 3) matrices (vectorised Rodrigues)."""
    r = np.atleast_2d(np.asarray(r, float))
    th = np.linalg.norm(r, axis=1)
    small = th < 1e-12
    ths = np.where(small, 1.0, th)
    k = r / ths[:, None]
    K = np.zeros((len(r), 3, 3))
    K[:, 0, 1], K[:, 0, 2] = -k[:, 2], k[:, 1]
    K[:, 1, 0], K[:, 1, 2] = k[:, 2], -k[:, 0]
    K[:, 2, 0], K[:, 2, 1] = -k[:, 1], k[:, 0]
    s = np.where(small, 0.0, np.sin(th))[:, None, None]
    c = np.where(small, 0.0, 1.0 - np.cos(th))[:, None, None]
    R = np.eye(3)[None] + s * K + c * (K @ K)
    if np.any(small):  # first order for tiny angles
        Ks = np.zeros((int(small.sum()), 3, 3))
        rs = r[small]
        Ks[:, 0, 1], Ks[:, 0, 2] = -rs[:, 2], rs[:, 1]
        Ks[:, 1, 0], Ks[:, 1, 2] = rs[:, 2], -rs[:, 0]
        Ks[:, 2, 0], Ks[:, 2, 1] = -rs[:, 1], rs[:, 0]
        R[small] = np.eye(3)[None] + Ks
    return R


def project_points(K: np.ndarray, dist: np.ndarray, T_cam_x: np.ndarray,
                   p_x: np.ndarray) -> np.ndarray:
    """(N, 3) points in frame x -> (N, 2) pixels through ``T_cam_x`` (4, 4)."""
    p_cam = np.asarray(p_x, float) @ T_cam_x[:3, :3].T + T_cam_x[:3, 3]
    return project_cam(K, dist, p_cam)


def _pose_gap(Ta: np.ndarray, Tb: np.ndarray, scale: float) -> float:
    """Discrepancy of two poses: rotation angle (rad) + translation / ``scale``."""
    dR = Ta[:3, :3].T @ Tb[:3, :3]
    ang = float(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
    return ang + float(np.linalg.norm(Ta[:3, 3] - Tb[:3, 3])) / scale


def _mean_pose(Ts: Sequence[np.ndarray]) -> np.ndarray:
    """Robust mean of poses: chordal mean rotation, median translation."""
    Rs = np.array([T[:3, :3] for T in Ts])
    R = orthonormalize(Rs.sum(axis=0))
    t = np.median(np.array([T[:3, 3] for T in Ts]), axis=0)
    return make_T(R, t)


def _cam_from_T(cam: Camera, K: np.ndarray, dist: np.ndarray, T_world_cam: np.ndarray) -> Camera:
    return cam.replace(K=K, dist=dist, R_world_cam=orthonormalize(T_world_cam[:3, :3]),
                       t_world_cam=T_world_cam[:3, 3], calibrated=True)


# ---- detection ----------------------------------------------------------------------
def to_grey(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) BGR or (H, W) -> (H, W) uint8 grey."""
    import cv2

    if image.ndim == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    return image


def _sample_grey(grey: np.ndarray, p: np.ndarray, half: int = 1) -> float:
    """Mean grey level of the (2 half + 1)^2 patch around sub-pixel point ``p``."""
    import cv2

    n = 2 * half + 1
    patch = cv2.getRectSubPix(grey.astype(np.float32), (n, n), (float(p[0]), float(p[1])))
    return float(patch.mean())


def canonical_chessboard_order(grid: np.ndarray, grey: np.ndarray,
                               target: ChessboardTarget) -> tuple[np.ndarray, bool]:
    """Put detected chessboard corners into the target's order.

    ``grid``: (rows, cols, 2) corners as OpenCV returns them (``cols`` per
    row). Returns the re-ordered (rows, cols, 2) grid and whether the order is
    still ambiguous (a symmetric board: the 180° turn looks the same).

    1. Handedness: seen from its printed side, the board's x (along a row)
       and y (along a column) appear with a positive cross product in image
       axes (u right, v down); a mirrored order is reversed along the rows.
    2. Colour: square (0, 0), diagonally outside the first corner, is black
       (our board convention). With cols + rows odd the 180° turn puts a white
       square there, so the turn is detected and undone; with cols + rows even
       both orders look alike, and the order whose x axis points more to the
       right in the image is taken (resolved across views by
       :func:`chain_extrinsics`).
    """
    g = np.array(grid, float)
    ax = g[0, -1] - g[0, 0]
    ay = g[-1, 0] - g[0, 0]
    if ax[0] * ay[1] - ax[1] * ay[0] < 0:
        g = g[:, ::-1]
    if target.symmetric:
        ax = g[0, -1] - g[0, 0]
        key = ax[0] if abs(ax[0]) > 0.2 * np.linalg.norm(ax) else ax[1]
        if key < 0:
            g = g[::-1, ::-1]
        return g, True
    ex = g[0, 1] - g[0, 0]
    ey = g[1, 0] - g[0, 0]
    p_origin_sq = g[0, 0] - 0.5 * ex - 0.5 * ey       # square (0, 0): black
    p_next_sq = g[0, 0] + 0.5 * ex - 0.5 * ey         # square (1, 0): white
    half = max(1, int(0.15 * min(np.linalg.norm(ex), np.linalg.norm(ey))))
    if _sample_grey(grey, p_origin_sq, half) > _sample_grey(grey, p_next_sq, half):
        g = g[::-1, ::-1]
    return g, False


def corner_window(square_px: float, clear_px: float | None = None) -> int:
    """Half-size (px) of the corner refinement window.

    A fraction of the square size, and below ``clear_px`` (the free space
    around a corner, e.g. up to the nearest ChArUco marker), clamped to
    [CORNER_WIN_MIN, CORNER_WIN_MAX].
    """
    win = CORNER_WIN_FRAC * square_px
    if clear_px is not None:
        win = min(win, clear_px - 1.0)
    return int(np.clip(np.floor(win), CORNER_WIN_MIN, CORNER_WIN_MAX))


def refine_corners(grey: np.ndarray, uv: np.ndarray, win: int) -> np.ndarray:
    """(N, 2) corners -> sub-pixel corners (``cv2.cornerSubPix``, half-size ``win``, on a lightly smoothed image)."""
    import cv2

    img = cv2.GaussianBlur(grey.astype(np.float32), (0, 0), CORNER_SMOOTH_SIGMA)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
    pts = np.ascontiguousarray(uv, np.float32).reshape(-1, 1, 2)
    out = cv2.cornerSubPix(img, pts, (win, win), (-1, -1), crit)
    return out.reshape(-1, 2).astype(float)


def consistent_corners(board_xy: np.ndarray, uv: np.ndarray, square: float) -> np.ndarray:
    """(N,) bool: the corners that agree with their neighbours (see :data:`CORNER_OUTLIER_PX`); all
    False when more than :data:`CORNER_MAX_DROP` of them do not.

    ``board_xy`` (N, 2) the corners on the board (m), ``uv`` (N, 2) in the image, ``square`` (m).
    """
    import cv2

    keep = np.ones(len(uv), bool)
    near = np.linalg.norm(board_xy[:, None] - board_xy[None], axis=2) <= CORNER_NEIGHBOURS * square
    np.fill_diagonal(near, False)
    for dropped in range(len(uv) + 1):
        if dropped > CORNER_MAX_DROP * len(uv):
            return np.zeros(len(uv), bool)
        err = np.zeros(len(uv))
        for i in np.flatnonzero(keep):
            nb = np.flatnonzero(near[i] & keep)
            if len(nb) < 6:
                continue
            H, _ = cv2.findHomography(board_xy[nb].astype(np.float64), uv[nb].astype(np.float64), 0)
            if H is None:
                continue
            q = H @ np.array([board_xy[i, 0], board_xy[i, 1], 1.0])
            err[i] = np.hypot(*(q[:2] / q[2] - uv[i]))
        worst = int(np.argmax(err))
        if err[worst] <= CORNER_OUTLIER_PX:
            break
        keep[worst] = False
    return keep


def view_sharpness(grey: np.ndarray, uv: np.ndarray) -> float:
    """Edge sharpness of the board region: high-percentile gradient / contrast (~1 / edge width px)."""
    import cv2

    x0, y0 = np.floor(uv.min(axis=0)).astype(int) - 2
    x1, y1 = np.ceil(uv.max(axis=0)).astype(int) + 3
    h, w = grey.shape
    patch = grey[max(0, y0):min(h, y1), max(0, x0):min(w, x1)].astype(np.float32)
    if patch.shape[0] < 5 or patch.shape[1] < 5:
        return 0.0
    gx = cv2.Sobel(patch, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(patch, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    g = np.hypot(gx, gy)
    contrast = float(np.percentile(patch, 95) - np.percentile(patch, 5))
    if contrast <= 1.0:
        return 0.0
    return float(np.percentile(g, 98)) / contrast


@dataclass
class _BoardDiagnostics:
    """Hints collected while detecting, for a helpful error when nothing is found."""

    marker_ids_seen: set = field(default_factory=set)
    sb_tries: int = 0
    sb_found: int = 0
    up_tries: int = 0
    up_found: int = 0


def _find_chessboard(grey: np.ndarray, target: ChessboardTarget, sector_based: bool,
                     diagnostics: _BoardDiagnostics | None):
    """(n, 1, 2) float32 inner corners of the whole board in ``grey`` (OpenCV's order), or None.

    Views wider than :data:`DETECT_MAX_WIDTH` are searched in a copy reduced by an integer factor
    (the corners returned in ``grey``'s pixels, for the refinement at full size)."""
    import cv2

    f = -(-grey.shape[1] // DETECT_MAX_WIDTH)
    small = grey if f < 2 else cv2.resize(grey, (grey.shape[1] // f, grey.shape[0] // f),
                                          interpolation=cv2.INTER_AREA)
    size = (target.cols, target.rows)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
    ok, corners = cv2.findChessboardCorners(small, size, flags=flags)
    if not ok and sector_based:
        ok, corners = cv2.findChessboardCornersSB(small, size, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
        if diagnostics is not None:
            diagnostics.sb_tries += 1
            diagnostics.sb_found += int(ok)
    if not ok:
        return None
    if f >= 2:   # INTER_AREA by f puts pixel centres at (x + 0.5) / f - 0.5
        corners = ((corners + 0.5) * f - 0.5).astype(np.float32)
    return corners


def _from_upscaled(uv, s: int) -> np.ndarray:
    """Pixel coordinates in an image upscaled ``s`` times by cv2.resize -> in the image (cv2.resize
    puts pixel centres at (x + 0.5) * s - 0.5)."""
    return ((np.asarray(uv, np.float32) + 0.5) / s - 0.5).astype(np.float32)


def detect_board(image: np.ndarray, target: ChessboardTarget | CharucoTarget,
                 camera: int = 0, frame: int = 0, detector=None,
                 diagnostics: _BoardDiagnostics | None = None,
                 sector_based: bool = True, upscaled: bool = True) -> Detection | None:
    """Find the board in one view; ``None`` when it is not found (whole, for a chessboard).

    ``detector``: a reusable ``cv2.aruco.CharucoDetector`` for ChArUco targets.
    Chessboards: OpenCV's classic detector, then (``sector_based``) the
    slower sector-based one, which finds small and oblique boards the classic
    one misses, then (``upscaled``, views narrower than :data:`BOARD_UPSCALE_WIDTH`)
    both in the view upscaled by :data:`CHESSBOARD_UPSCALE`. ``diagnostics.sb_tries``/``sb_found``
    and ``up_tries``/``up_found`` count those calls and finds. Corners found in an upscaled view
    are refined there (:data:`BOARD_UPSCALE_WIDTH`) and returned in the view's pixels.
    """
    import cv2

    grey = to_grey(image)
    if isinstance(target, ChessboardTarget):
        corners = _find_chessboard(grey, target, sector_based, diagnostics)
        img, s = grey, 1   # the image the corners are refined in, its scale
        # (not where the upscaled view would be reduced again for the detectors: the same search twice)
        if corners is None and upscaled and grey.shape[1] < BOARD_UPSCALE_WIDTH \
                and grey.shape[1] * CHESSBOARD_UPSCALE <= DETECT_MAX_WIDTH:
            big = cv2.resize(grey, None, fx=CHESSBOARD_UPSCALE, fy=CHESSBOARD_UPSCALE, interpolation=cv2.INTER_CUBIC)
            corners = _find_chessboard(big, target, sector_based, None)
            if diagnostics is not None:
                diagnostics.up_tries += 1
                diagnostics.up_found += int(corners is not None)
            img, s = big, CHESSBOARD_UPSCALE
        if corners is None:
            return None
        grid = corners.reshape(target.rows, target.cols, 2)
        grid, ambiguous = canonical_chessboard_order(grid, img, target)
        uv = grid.reshape(-1, 2)
        # the smaller spacing counts: a foreshortened board's squares are narrow one way
        sq = float(min(np.percentile(np.linalg.norm(np.diff(grid, axis=1), axis=2), 20),
                       np.percentile(np.linalg.norm(np.diff(grid, axis=0), axis=2), 20)))
        uv = refine_corners(img, uv, corner_window(sq))
        if s > 1:
            uv = _from_upscaled(uv, s).astype(float)
        ids = target.ids()
        ok = consistent_corners(target.points()[ids, :2], uv, target.square)
        if not ok.any():
            return None
        return Detection(camera, frame, ids[ok], uv[ok], view_sharpness(grey, uv), ambiguous)
    if detector is None:
        detector = make_charuco_detector(target)
    ch_corners, ch_ids, m_corners, m_ids, img, s = detect_charuco(detector, grey)
    if m_ids is not None and diagnostics is not None:
        diagnostics.marker_ids_seen.update(int(i) for i in np.ravel(m_ids))
    if ch_ids is None or len(ch_ids) < MIN_CHARUCO_CORNERS:
        return None
    ids = np.ravel(ch_ids).astype(int)
    uv = ch_corners.reshape(-1, 2).astype(float)
    pts = target.points()[ids]
    # collinear corners (one row of the board) give no homography
    centred = pts[:, :2] - pts[:, :2].mean(axis=0)
    if np.linalg.svd(centred, compute_uv=False)[-1] < 0.5 * target.square:
        return None
    order = np.argsort(ids)
    ids, uv = ids[order], uv[order]
    # local square size in pixels from neighbouring ids
    cols = target.inner_corners[0]
    pos = {int(i): p for i, p in zip(ids, uv)}
    d = [np.linalg.norm(pos[i + step] - pos[i]) for i in pos for step in (1, cols)
         if i + step in pos and (step == cols or (i + 1) % cols)]
    sq = float(np.percentile(d, 20)) if d else 10.0
    # Markers next to a corner bias its refinement: the detected ones are
    # painted white; a corner next to a marker that was not found (OpenCV
    # interpolated it) is dropped, its refinement would be pulled off.
    seen = set(int(i) for i in np.ravel(m_ids)) if m_ids is not None else set()
    adj = charuco_corner_markers(target)
    free = np.array([all(m in seen for m in adj[i]) for i in ids])
    if free.sum() < MIN_CHARUCO_CORNERS:
        return None
    ids, uv = ids[free], uv[free]
    painted = paint_out_markers(img, m_corners, target)
    uv = refine_corners(painted, uv, corner_window(sq))
    if s > 1:
        uv = _from_upscaled(uv, s).astype(float)
    ok = consistent_corners(target.points()[ids, :2], uv, target.square)
    if ok.sum() < MIN_CHARUCO_CORNERS:
        return None
    return Detection(camera, frame, ids[ok], uv[ok], view_sharpness(grey, uv), False)


def charuco_corner_markers(target: CharucoTarget) -> list[tuple[int, ...]]:
    """Per ChArUco corner id the ids of the markers in the (up to two) white squares touching it."""
    board = target.cv_board()
    centres = np.array(board.getObjPoints()).mean(axis=1)[:, :2]
    mids = np.ravel(board.getIds())
    corners = np.array(board.getChessboardCorners())[:, :2]
    out = []
    for c in corners:
        near = np.linalg.norm(centres - c, axis=1) < 0.75 * target.square
        out.append(tuple(int(m) for m in mids[near]))
    return out


def paint_out_markers(grey: np.ndarray, marker_corners, target: CharucoTarget) -> np.ndarray:
    """A copy of ``grey`` with every detected marker filled with its square's white level."""
    import cv2

    img = grey.copy()
    if marker_corners is None:
        return img
    gap = (target.square - target.marker) / 2
    for mc in marker_corners:
        q = np.asarray(mc, float).reshape(4, 2)
        ctr = q.mean(axis=0)
        side = float(np.mean(np.linalg.norm(q - np.roll(q, 1, axis=0), axis=1)))
        # grow by up to half the white gap (at least one pixel) beyond the marker edge
        grow_px = max(1.0, 0.5 * gap / target.marker * side)
        poly = ctr + (q - ctr) * (1 + 2 * grow_px / max(side, 1.0))
        sq_poly = ctr + (q - ctr) * (target.square / target.marker)
        x0, y0 = np.floor(sq_poly.min(axis=0)).astype(int)
        x1, y1 = np.ceil(sq_poly.max(axis=0)).astype(int)
        h, w = img.shape
        patch = grey[max(0, y0):min(h, y1 + 1), max(0, x0):min(w, x1 + 1)]
        if patch.size == 0:
            continue
        white = float(np.percentile(patch, 90))
        cv2.fillConvexPoly(img, np.round(poly * 16).astype(np.int32), int(round(white)),
                           lineType=cv2.LINE_AA, shift=4)
    return img


def detect_charuco(detector, grey: np.ndarray):
    """``detector.detectBoard`` of ``grey`` (H, W) uint8, and of it upscaled (see
    :data:`BOARD_UPSCALE_WIDTH`): the result with more ChArUco corners, as (charuco corners (n, 1, 2),
    their ids, marker corners ((1, 4, 2) each), their ids, the image they are in, its scale: 1 for
    ``grey`` itself)."""
    import cv2

    best = detector.detectBoard(grey) + (grey, 1)
    s = -(-BOARD_UPSCALE_WIDTH // grey.shape[1])
    if s < 2:
        return best
    big = cv2.resize(grey, None, fx=s, fy=s, interpolation=cv2.INTER_CUBIC)
    up = detector.detectBoard(big) + (big, s)

    def count(ids):
        return 0 if ids is None else len(ids)

    return up if count(up[1]) > count(best[1]) else best


def make_charuco_detector(target: CharucoTarget):
    import cv2

    params = cv2.aruco.CharucoParameters()
    params.minMarkers = 1
    params.tryRefineMarkers = True  # look for missed markers where the board layout puts them
    det = cv2.aruco.DetectorParameters()
    det.minMarkerPerimeterRate = 0.01  # small markers of a distant board
    det.perspectiveRemovePixelPerCell = 8
    det.perspectiveRemoveIgnoredMarginPerCell = 0.25
    return cv2.aruco.CharucoDetector(target.cv_board(), params, det)


def board_size_hint(image: np.ndarray, target: ChessboardTarget) -> tuple[int, int] | None:
    """An inner-corner count near the target's that the view does show (for error messages)."""
    import cv2

    grey = to_grey(image)
    c, r = target.inner_corners
    cands = {(c + dc, r + dr) for dc in (-1, 0, 1) for dr in (-1, 0, 1)} | {(r, c), (c + 1, r + 1),
                                                                            (c - 1, r - 1)}
    cands.discard((c, r))
    sizes = [s for s in sorted(cands) if min(s) >= 3]
    for size in sizes:
        ok, _ = cv2.findChessboardCorners(grey, size, flags=cv2.CALIB_CB_FAST_CHECK
                                          | cv2.CALIB_CB_ADAPTIVE_THRESH)
        if ok:
            return size
    for size in sizes:
        ok, _ = cv2.findChessboardCornersSB(grey, size, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
        if ok:
            return size
    return None


class BoardCollector:
    """Accumulates board detections over a stream of frames (one view list per frame).

    Keeps, per camera, the images of the frames with the most corners (for
    overlays) and of the first frame that camera finds the board in.
    """

    #: Images kept per camera for overlays.
    KEEP_IMAGES = 3
    #: Views kept (from frames 0, 10, 20, ...) to explain a target that is never found.
    SAMPLE_VIEWS = 4

    def __init__(self, rig: Rig, target: ChessboardTarget | CharucoTarget):
        self.rig = rig
        self.target = target
        self.detections: list[Detection] = []
        self.n_frames = 0
        self.images: list[dict[int, np.ndarray]] = [dict() for _ in rig.cameras]
        self._score: list[dict[int, int]] = [dict() for _ in rig.cameras]
        self._first: list[int | None] = [None] * len(rig.cameras)
        self.diagnostics = _BoardDiagnostics()
        self._sample_views: list[np.ndarray] = []
        self._detector = make_charuco_detector(target) if isinstance(target, CharucoTarget) else None

    def add(self, frame: int, views: Sequence[np.ndarray]) -> None:
        self.n_frames = max(self.n_frames, frame + 1)
        if len(views) != len(self.rig.cameras):
            raise CalibrationError(f"frame {frame}: {len(views)} views for "
                                   f"{len(self.rig.cameras)} cameras")
        if len(self._sample_views) < self.SAMPLE_VIEWS and frame % 10 == 0:
            self._sample_views.extend(v.copy() for v in views[: self.SAMPLE_VIEWS - len(self._sample_views)])
        for i, img in enumerate(views):
            cam = self.rig.cameras[i]
            if img.shape[1] != cam.width or img.shape[0] != cam.height:
                raise CalibrationError(f"frame {frame}: view of {cam.name} is {img.shape[1]}x"
                                       f"{img.shape[0]}, the rig says {cam.width}x{cam.height}")
            dg = self.diagnostics
            # the sector-based detector costs ~10x the classic one; once it has
            # been tried often without finding anything the classic one missed,
            # this recording does not need it
            sb = dg.sb_tries < SB_TRIAL or dg.sb_found > 0
            up = dg.up_tries < SB_TRIAL or dg.up_found > 0   # (the same for the upscaled search)
            det = detect_board(img, self.target, i, frame, self._detector, dg, sector_based=sb, upscaled=up)
            if det is None:
                continue
            self.detections.append(det)
            self._keep(i, frame, img, len(det.ids))

    def _keep(self, i: int, frame: int, img: np.ndarray, score: int) -> None:
        if self._first[i] is None:
            self._first[i] = frame
            self.images[i][frame] = img.copy()
            return
        sc = self._score[i]
        sc[frame] = score
        best = sorted(sc, key=lambda f: (-sc[f], f))[: self.KEEP_IMAGES]
        if frame in best:
            self.images[i][frame] = img.copy()
        for f in list(self.images[i]):
            if f != self._first[i] and f not in best:
                del self.images[i][f]
                sc.pop(f, None)

    def never_found_message(self, source: str) -> str:
        """The one-line error for a target found nowhere, with a hint at what the views do show."""
        import cv2

        t = self.target
        msg = f"{source}: target ({t.describe()}) never found in any camera ({self.n_frames} frames)"
        if isinstance(t, ChessboardTarget):
            for img in self._sample_views:
                hint = board_size_hint(img, t)
                if hint is not None:
                    return (msg + f"; the views show a board of {hint[0]}x{hint[1]} inner corners: "
                            "check inner_corners in the target file (inner corners, not squares)")
            return msg
        seen = set(self.diagnostics.marker_ids_seen)
        det = cv2.aruco.ArucoDetector(t.cv_dictionary())
        for img in self._sample_views:
            _, ids, _ = det.detectMarkers(to_grey(img))
            if ids is not None:
                seen.update(int(i) for i in np.ravel(ids))
        if seen:
            top = max(seen)
            if top >= t.n_markers:
                return (msg + f"; ArUco markers with ids up to {top} seen but a "
                        f"{t.squares[0]}x{t.squares[1]} board holds ids 0..{t.n_markers - 1}: "
                        "check squares in the target file")
            return msg + "; ArUco markers seen but no board corners: check squares, marker and legacy"
        return msg


# ---- view selection -----------------------------------------------------------------
def select_views(detections: list[Detection], n_cameras: int, max_views: int = MAX_VIEWS_PER_CAMERA,
                 keep_frames: Iterable[int] = ()) -> tuple[list[Detection], dict[str, int]]:
    """Keep the views that see the board well.

    Rejects blurred views (sharpness below :data:`BLUR_REL` of the camera's
    median) and repeats (every common corner within :data:`DUPLICATE_PX` on
    average of an accepted view of that camera, e.g. a board held still).
    Frames seen by more cameras are considered first, so a still board keeps
    the same frame in every camera. ``keep_frames`` are never rejected as
    repeats or for the cap. Returns the kept detections and rejection counts.
    """
    keep_frames = set(keep_frames)
    by_cam: list[list[Detection]] = [[] for _ in range(n_cameras)]
    for d in detections:
        by_cam[d.camera].append(d)
    med = [float(np.median([d.sharpness for d in ds])) if ds else 0.0 for ds in by_cam]
    n_seen: dict[int, int] = {}
    for d in detections:
        n_seen[d.frame] = n_seen.get(d.frame, 0) + 1
    order = sorted(detections, key=lambda d: (d.frame not in keep_frames, -n_seen[d.frame],
                                              -len(d.ids), d.frame))
    kept: list[list[Detection]] = [[] for _ in range(n_cameras)]
    rejected = {"blurred": 0, "duplicate": 0, "over_cap": 0}
    for d in order:
        c = d.camera
        if d.frame not in keep_frames:
            if d.sharpness < BLUR_REL * med[c]:
                rejected["blurred"] += 1
                continue
            if any(_is_repeat(d, k) for k in kept[c]):
                rejected["duplicate"] += 1
                continue
            if len(kept[c]) >= max_views:
                rejected["over_cap"] += 1
                continue
        kept[c].append(d)
    out = sorted((d for ks in kept for d in ks), key=lambda d: (d.frame, d.camera))
    return out, rejected


def _is_repeat(a: Detection, b: Detection) -> bool:
    common, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
    if len(common) < 0.5 * min(len(a.ids), len(b.ids)):
        return False
    return float(np.mean(np.linalg.norm(a.uv[ia] - b.uv[ib], axis=1))) < DUPLICATE_PX


# ---- intrinsics ---------------------------------------------------------------------
def _cv_flags(model: str) -> int:
    import cv2

    est = set(DISTORTION_MODELS[model])
    flags = 0
    if 0 not in est:
        flags |= cv2.CALIB_FIX_K1
    if 1 not in est:
        flags |= cv2.CALIB_FIX_K2
    if 4 not in est:
        flags |= cv2.CALIB_FIX_K3
    if 2 not in est:
        flags |= cv2.CALIB_ZERO_TANGENT_DIST
    return flags


def calibrate_intrinsics(camera: Camera, views: list[Detection], target: Target,
                         model: str = DEFAULT_DISTORTION,
                         fixed: tuple[np.ndarray, np.ndarray] | None = None
                         ) -> tuple[np.ndarray, np.ndarray, list[np.ndarray], np.ndarray]:
    """One camera from its board views: K (3, 3), dist (5,), per view T_cam_board, per-view RMS (V,).

    ``fixed``: known (K, dist); then only the view poses are solved (PnP).
    """
    import cv2

    pts = target.points()
    obj = [pts[v.ids].astype(np.float32) for v in views]
    img = [v.uv.astype(np.float32) for v in views]
    if fixed is not None:
        K, dist = (np.asarray(a, float) for a in fixed)
        Ts = []
        for o, p in zip(obj, img):
            ok, rv, tv = cv2.solvePnP(o, p, K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
            Ts.append(make_T(cv2.Rodrigues(rv)[0], tv.ravel()))
    else:
        try:
            rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(
                obj, img, camera.size, None, None, flags=_cv_flags(model),
                criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12))
        except cv2.error as exc:
            raise CalibrationError(f"camera {camera.name}: intrinsic calibration failed "
                                   f"({str(exc).strip().splitlines()[-1]})") from None
        dist = np.ravel(dist)[:5]
        dist = np.concatenate([dist, np.zeros(5 - len(dist))])
        Ts = [make_T(cv2.Rodrigues(rv)[0], tv.ravel()) for rv, tv in zip(rvecs, tvecs)]
    errs = np.array([np.sqrt(np.mean(np.sum((project_points(K, dist, T, o) - p) ** 2, axis=1)))
                     for T, o, p in zip(Ts, obj, img)])
    return np.asarray(K, float), dist, Ts, errs


def select_distortion(rig: Rig, views: list[Detection], target: Target, min_views: int = MIN_VIEWS) -> str:
    """The model of :data:`AUTO_DISTORTION` with the lowest BIC of the cameras' intrinsic fits.

    ``views``: the detections the cameras are calibrated from (a camera with fewer than
    ``min_views`` is left to the caller's error).
    """
    best, scores = None, []
    for model in AUTO_DISTORTION:
        rss, n, k = 0.0, 0, 0
        for c, cam in enumerate(rig.cameras):
            vs = [d for d in views if d.camera == c]
            if len(vs) < min_views:
                continue
            try:
                _, _, _, errs = calibrate_intrinsics(cam, vs, target, model)
            except CalibrationError:   # this model does not fit this camera's views: not a candidate
                rss = np.inf
                break
            counts = np.array([len(d.ids) for d in vs])
            rss += float(np.sum(counts * errs**2))   # errs: per-view RMS over the view's points
            n += 2 * int(counts.sum())
            k += 4 + len(DISTORTION_MODELS[model])
        if not np.isfinite(rss):
            continue
        if n == 0:   # no camera has enough views: the caller's own check reports it
            return AUTO_DISTORTION[-1]
        bic = n * np.log(max(rss, 1e-300) / n) + k * np.log(n)
        scores.append(f"{model} {bic:.1f}")
        if best is None or bic < best[0]:
            best = (bic, model)
    if best is None:
        return AUTO_DISTORTION[-1]   # the caller's own fit reports why
    log.info("distortion model %s (BIC: %s)", best[1], ", ".join(scores))
    return best[1]


# ---- extrinsics: chaining through shared frames ------------------------------------
def board_flip(target: Target) -> np.ndarray:
    """(4, 4) the 180° turn of a board about its centre normal (maps the board onto itself)."""
    pts = target.points()
    cx, cy = pts[:, 0].max(), pts[:, 1].max()
    return np.array([[-1.0, 0, 0, cx], [0, -1.0, 0, cy], [0, 0, 1.0, 0], [0, 0, 0, 1.0]])


def world_from_reference(floor: bool) -> np.ndarray:
    """(4, 4) T_world_board of the reference board: identity, or the floor turn (see module doc)."""
    return make_T(np.diag([1.0, -1.0, -1.0]), np.zeros(3)) if floor else np.eye(4)


@dataclass
class _Chain:
    T_world_cam: dict[int, np.ndarray]
    T_world_board: dict[int, np.ndarray]
    flipped: dict[tuple[int, int], bool]


def chain_extrinsics(obs: dict[tuple[int, int], np.ndarray], ambiguous: set[tuple[int, int]],
                     n_cameras: int, ref_frame: int, ref_camera: int, T_world_ref: np.ndarray,
                     flip: np.ndarray, scale: float, names: Sequence[str]) -> _Chain:
    """Place all cameras and board poses in the world from per-view poses.

    ``obs``: (camera, frame) -> T_cam_board (4, 4); ``ambiguous``: views whose
    labelling may be the 180° turn (``T @ flip``). The reference view fixes the
    world; frames are placed from placed cameras, cameras from placed frames,
    alternately (most links first). Flips of ambiguous views are chosen to agree
    with what is placed; a camera's own flip is chosen by consensus over all its
    links. Raises CalibrationError naming a camera not linked to the others.
    """
    cams_of: dict[int, list[int]] = {}
    frames_of: dict[int, list[int]] = {}
    for (c, f) in obs:
        cams_of.setdefault(f, []).append(c)
        frames_of.setdefault(c, []).append(f)
    T_wc: dict[int, np.ndarray] = {}
    T_wb: dict[int, np.ndarray] = {ref_frame: T_world_ref}
    flipped: dict[tuple[int, int], bool] = {(ref_camera, ref_frame): False}
    T_wc[ref_camera] = T_world_ref @ inv_T(obs[(ref_camera, ref_frame)])

    def cands(c, f):
        T = obs[(c, f)]
        return [(False, T), (True, T @ flip)] if (c, f) in ambiguous else [(False, T)]

    while True:
        progress = False
        # frames seen by placed cameras
        for f, cs in sorted(cams_of.items()):
            placed = [c for c in cs if c in T_wc]
            if f in T_wb or not placed:
                continue
            c0 = placed[0]  # defines this frame's labelling of a symmetric board
            flipped[(c0, f)] = False
            T0 = T_wc[c0] @ obs[(c0, f)]
            est = [T0]
            for c in placed[1:]:
                k, T = min(cands(c, f), key=lambda kt: _pose_gap(T_wc[c] @ kt[1], T0, scale))
                flipped[(c, f)] = k
                est.append(T_wc[c] @ T)
            T_wb[f] = _mean_pose(est)
            progress = True
        # flips of placed cameras' views of placed frames
        for (c, f) in obs:
            if c in T_wc and f in T_wb and (c, f) not in flipped:
                k, _ = min(cands(c, f), key=lambda kt: _pose_gap(T_wc[c] @ kt[1], T_wb[f], scale))
                flipped[(c, f)] = k
        # the unplaced camera with the most links to placed frames
        best, links = None, []
        for c in range(n_cameras):
            if c in T_wc:
                continue
            lk = [f for f in frames_of.get(c, []) if f in T_wb]
            if len(lk) > len(links):
                best, links = c, lk
        if best is not None:
            T_wc[best] = _place_camera(best, links, cands, T_wb, T_wc, scale, flipped, names)
            progress = True
        if not progress:
            break
    for c in range(n_cameras):
        if c not in T_wc:
            seen = sorted(frames_of.get(c, []))
            if not seen:
                raise CalibrationError(f"camera {names[c]} never sees the target")
            raise CalibrationError(
                f"camera {names[c]} shares no frame with the other cameras (it sees the target "
                f"in frames {', '.join(str(f) for f in seen[:8])}{'...' if len(seen) > 8 else ''}"
                f"): show the board to it and a neighbour at once")
    return _Chain(T_wc, T_wb, flipped)


def _place_camera(c, links, cands, T_wb, T_wc, scale, flipped, names) -> np.ndarray:
    """T_world_cam of camera ``c`` from its views of placed frames (flip consensus)."""
    options = {f: [(k, T_wb[f] @ inv_T(T)) for k, T in cands(c, f)] for f in links}
    best_score, best_choice = np.inf, None
    for k0, T0 in options[links[0]]:
        choice = {links[0]: (k0, T0)}
        score = 0.0
        for f in links[1:]:
            k, T = min(options[f], key=lambda kt: _pose_gap(kt[1], T0, scale))
            choice[f] = (k, T)
            score += _pose_gap(T, T0, scale)
        if len(links) == 1 and len(options[links[0]]) > 1:
            # one ambiguous link: prefer the camera whose image "down" agrees with the others'
            downs = np.array([T[:3, 1] for T in T_wc.values()])
            score = -float(np.dot(T0[:3, 1], downs.mean(axis=0)))
        if score < best_score:
            best_score, best_choice = score, choice
    if len(links) == 1 and len(options[links[0]]) > 1:
        log.warning("camera %s links to the others through one view of a symmetric board; its "
                    "orientation is a guess (use a board with one odd and one even corner count)",
                    names[c])
    for f, (k, _) in best_choice.items():
        flipped[(c, f)] = k
    return _mean_pose([T for _, T in best_choice.values()])


# ---- bundle adjustment --------------------------------------------------------------
@dataclass
class _Problem:
    """Flattened observations and the parameter layout of the joint adjustment."""

    cam_idx: np.ndarray      # (M,) camera index of each point
    frame_slot: np.ndarray   # (M,) index into the frame list (-1: the reference frame)
    X: np.ndarray            # (M, 3) board points
    uv: np.ndarray           # (M, 2) observed pixels
    est: tuple[int, ...]     # estimated distortion coefficients
    n_intr: int              # intrinsic parameters per camera (0 when fixed)
    n_cam: int
    frames: list[int]        # non-reference frames, slot order
    T_world_ref: np.ndarray
    fixed_K: list[np.ndarray]
    fixed_dist: list[np.ndarray]

    @property
    def cam_block(self) -> int:
        return self.n_intr + 6


def _pack(prob: _Problem, Ks, dists, T_wc: dict[int, np.ndarray], T_wb: dict[int, np.ndarray]) -> np.ndarray:
    x = []
    for c in range(prob.n_cam):
        if prob.n_intr:
            K = Ks[c]
            x += [K[0, 0], K[1, 1], K[0, 2], K[1, 2]] + [dists[c][i] for i in prob.est]
        T_cw = inv_T(T_wc[c])
        x += list(log_so3(T_cw[:3, :3])) + list(T_cw[:3, 3])
    for f in prob.frames:
        x += list(log_so3(T_wb[f][:3, :3])) + list(T_wb[f][:3, 3])
    return np.array(x, float)


def _unpack(prob: _Problem, x: np.ndarray):
    """-> Ks (C, 3, 3), dists (C, 5), R_cam_world (C, 3, 3), t_cam_world (C, 3), R_wb (F, 3, 3), t_wb (F, 3)."""
    C = prob.n_cam
    cb = x[: C * prob.cam_block].reshape(C, prob.cam_block)
    Ks = np.zeros((C, 3, 3))
    dists = np.zeros((C, 5))
    if prob.n_intr:
        Ks[:, 0, 0], Ks[:, 1, 1], Ks[:, 0, 2], Ks[:, 1, 2] = cb[:, 0], cb[:, 1], cb[:, 2], cb[:, 3]
        Ks[:, 2, 2] = 1.0
        for j, i in enumerate(prob.est):
            dists[:, i] = cb[:, 4 + j]
    else:
        Ks = np.array(prob.fixed_K)
        dists = np.array(prob.fixed_dist)
    R_cw = rotvec_to_matrix(cb[:, prob.n_intr:prob.n_intr + 3])
    t_cw = cb[:, prob.n_intr + 3:prob.n_intr + 6]
    fb = x[C * prob.cam_block:].reshape(-1, 6)
    R_wb = rotvec_to_matrix(fb[:, :3]) if len(fb) else np.zeros((0, 3, 3))
    t_wb = fb[:, 3:]
    return Ks, dists, R_cw, t_cw, R_wb, t_wb


def _left_jacobian(r: np.ndarray) -> np.ndarray:
    """(N, 3) rotation vectors -> (N, 3, 3) left Jacobians of SO(3): exp(r + d) ~ exp(J d) exp(r)."""
    th = np.linalg.norm(r, axis=1)
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    K = np.zeros((len(r), 3, 3))
    K[:, 0, 1], K[:, 0, 2] = -r[:, 2], r[:, 1]
    K[:, 1, 0], K[:, 1, 2] = r[:, 2], -r[:, 0]
    K[:, 2, 0], K[:, 2, 1] = -r[:, 1], r[:, 0]
    a = np.where(small, 0.5, (1 - np.cos(ths)) / ths**2)[:, None, None]
    b = np.where(small, 1.0 / 6.0, (ths - np.sin(ths)) / ths**3)[:, None, None]
    return np.eye(3)[None] + a * K + b * (K @ K)


def _skew_n(v: np.ndarray) -> np.ndarray:
    S = np.zeros((len(v), 3, 3))
    S[:, 0, 1], S[:, 0, 2] = -v[:, 2], v[:, 1]
    S[:, 1, 0], S[:, 1, 2] = v[:, 2], -v[:, 0]
    S[:, 2, 0], S[:, 2, 1] = -v[:, 1], v[:, 0]
    return S


def _model(x: np.ndarray, prob: _Problem, jac: bool = False):
    """Projected pixels (M, 2) and, with ``jac``, the sparse Jacobian (2M, n) of the adjustment."""
    C = prob.n_cam
    Ks, dists, R_cw, t_cw, R_wb, t_wb = _unpack(prob, x)
    R_all = np.concatenate([R_wb, prob.T_world_ref[None, :3, :3]])
    t_all = np.concatenate([t_wb, prob.T_world_ref[None, :3, 3]])
    fs = prob.frame_slot  # -1 picks the appended reference pose
    q_w = np.einsum("nij,nj->ni", R_all[fs], prob.X)
    p_w = q_w + t_all[fs]
    ci = prob.cam_idx
    q_c = np.einsum("nij,nj->ni", R_cw[ci], p_w)
    p_c = q_c + t_cw[ci]
    z = np.where(np.abs(p_c[:, 2]) < 1e-9, 1e-9, p_c[:, 2])
    xn, yn = p_c[:, 0] / z, p_c[:, 1] / z
    k1, k2, p1, p2, k3 = dists[ci].T
    r2 = xn * xn + yn * yn
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    xd = xn * radial + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn)
    yd = yn * radial + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn
    fx, fy, cx, cy = Ks[ci, 0, 0], Ks[ci, 1, 1], Ks[ci, 0, 2], Ks[ci, 1, 2]
    uv = np.stack([fx * xd + Ks[ci, 0, 1] * yd + cx, fy * yd + cy], axis=1)
    if not jac:
        return uv, None
    from scipy.sparse import csr_matrix

    M = len(xn)
    # d(xd, yd)/d(xn, yn)
    dr = k1 + 2 * k2 * r2 + 3 * k3 * r2**2
    D = np.empty((M, 2, 2))
    D[:, 0, 0] = radial + 2 * xn * xn * dr + 2 * p1 * yn + 6 * p2 * xn
    D[:, 0, 1] = 2 * xn * yn * dr + 2 * p1 * xn + 2 * p2 * yn
    D[:, 1, 0] = D[:, 0, 1]
    D[:, 1, 1] = radial + 2 * yn * yn * dr + 6 * p1 * yn + 2 * p2 * xn
    Dn = np.zeros((M, 2, 3))  # d(xn, yn)/d p_c
    Dn[:, 0, 0] = 1 / z
    Dn[:, 0, 2] = -xn / z
    Dn[:, 1, 1] = 1 / z
    Dn[:, 1, 2] = -yn / z
    F = np.zeros((M, 2, 2))
    F[:, 0, 0], F[:, 0, 1], F[:, 1, 1] = fx, Ks[ci, 0, 1], fy
    J_pc = F @ D @ Dn                                       # (M, 2, 3)
    blocks = []                                             # (M, 2, k) per parameter group
    cols = []                                               # (M, k) column indices
    base_c = ci * prob.cam_block
    if prob.n_intr:
        Ji = np.zeros((M, 2, prob.n_intr))
        Ji[:, 0, 0], Ji[:, 1, 1], Ji[:, 0, 2], Ji[:, 1, 3] = xd, yd, 1.0, 1.0
        ddist = {0: (xn * r2, yn * r2), 1: (xn * r2**2, yn * r2**2),
                 2: (2 * xn * yn, r2 + 2 * yn * yn), 3: (r2 + 2 * xn * xn, 2 * xn * yn),
                 4: (xn * r2**3, yn * r2**3)}
        for j, i in enumerate(prob.est):
            gx, gy = ddist[i]
            Ji[:, 0, 4 + j] = fx * gx + Ks[ci, 0, 1] * gy
            Ji[:, 1, 4 + j] = fy * gy
        blocks.append(Ji)
        cols.append(base_c[:, None] + np.arange(prob.n_intr)[None])
    rv_c = x[: C * prob.cam_block].reshape(C, prob.cam_block)[:, prob.n_intr:prob.n_intr + 3]
    J_rc = -_skew_n(q_c) @ _left_jacobian(rv_c)[ci]
    blocks.append(np.concatenate([J_pc @ J_rc, J_pc], axis=2))
    cols.append(base_c[:, None] + prob.n_intr + np.arange(6)[None])
    has = fs >= 0
    if np.any(has):
        fb = x[C * prob.cam_block:].reshape(-1, 6)
        J_pw = J_pc[has] @ R_cw[ci[has]]
        J_rb = -_skew_n(q_w[has]) @ _left_jacobian(fb[:, :3])[fs[has]]
        Jf = np.zeros((M, 2, 6))
        Jf[has] = np.concatenate([J_pw @ J_rb, J_pw], axis=2)
        colf = np.zeros((M, 6), np.int64)
        colf[has] = C * prob.cam_block + fs[has, None] * 6 + np.arange(6)[None]
        blocks.append(Jf)
        cols.append(colf)
    vals = np.concatenate(blocks, axis=2)                   # (M, 2, k)
    cidx = np.concatenate(cols, axis=1)                     # (M, k)
    valid = np.concatenate([np.ones((M, vals.shape[2] - (6 if np.any(has) else 0)), bool)]
                           + ([np.repeat(has[:, None], 6, axis=1)] if np.any(has) else []), axis=1)
    rows = (2 * np.arange(M))[:, None, None] + np.arange(2)[None, :, None]
    rows = np.broadcast_to(rows, vals.shape)
    cc = np.broadcast_to(cidx[:, None, :], vals.shape)
    vv = np.broadcast_to(valid[:, None, :], vals.shape)
    n = C * prob.cam_block + 6 * len(prob.frames)
    J = csr_matrix((vals[vv], (rows[vv], cc[vv])), shape=(2 * M, n))
    return uv, J


def _residuals(x: np.ndarray, prob: _Problem) -> np.ndarray:
    return (_model(x, prob)[0] - prob.uv).ravel()


def _jacobian(x: np.ndarray, prob: _Problem):
    return _model(x, prob, jac=True)[1]


def bundle_adjust(detections: list[Detection], target: Target, Ks, dists,
                  T_wc: dict[int, np.ndarray], T_wb: dict[int, np.ndarray], ref_frame: int,
                  n_cameras: int, model: str = DEFAULT_DISTORTION, fix_intrinsics: bool = False,
                  ) -> tuple[list[np.ndarray], list[np.ndarray], dict[int, np.ndarray],
                             dict[int, np.ndarray], np.ndarray, np.ndarray]:
    """Joint refinement of all cameras and board poses over all observations.

    Minimises the reprojection error of every board point in every view
    (``least_squares``, trust-region reflective, sparse finite-difference
    Jacobian, soft-L1 loss of scale :data:`ROBUST_SCALE_PX`). The reference
    frame's board pose stays fixed: it defines the world. A second pass drops
    gross outliers. Returns Ks, dists, T_world_cam, T_world_board, the final
    per-point residual norms (M,) and a (M,) mask of points kept.
    """
    from scipy.optimize import least_squares

    pts = target.points()
    frames = sorted({d.frame for d in detections} - {ref_frame})
    slot = {f: i for i, f in enumerate(frames)}
    slot[ref_frame] = -1
    cam_idx = np.concatenate([np.full(len(d.ids), d.camera) for d in detections])
    frame_slot = np.concatenate([np.full(len(d.ids), slot[d.frame]) for d in detections])
    X = np.concatenate([pts[d.ids] for d in detections])
    uv = np.concatenate([d.uv for d in detections])
    est = DISTORTION_MODELS[model]
    keep = np.ones(len(X), bool)
    x = None
    for it in range(2):
        prob = _Problem(cam_idx[keep], frame_slot[keep], X[keep], uv[keep], est,
                        0 if fix_intrinsics else 4 + len(est), n_cameras, frames, T_wb[ref_frame],
                        list(Ks), list(dists))
        x0 = _pack(prob, Ks, dists, T_wc, T_wb) if x is None else x
        res = least_squares(_residuals, x0, jac=_jacobian, method="trf", tr_solver="lsmr",
                            tr_options={"atol": LSMR_TOL, "btol": LSMR_TOL, "maxiter": LSMR_MAXITER},
                            loss="soft_l1", f_scale=ROBUST_SCALE_PX, x_scale="jac",
                            xtol=LSQ_TOL, ftol=LSQ_TOL, gtol=LSQ_TOL, max_nfev=200, args=(prob,))
        log.debug("bundle adjustment: %s after %d evaluations", res.message, res.nfev)
        x = res.x
        full = _Problem(cam_idx, frame_slot, X, uv, est, prob.n_intr, n_cameras, frames,
                        T_wb[ref_frame], list(Ks), list(dists))
        err = np.linalg.norm(_residuals(x, full).reshape(-1, 2), axis=1)
        limit = max(OUTLIER_MIN_PX, OUTLIER_REL * float(np.median(err)))
        new_keep = err <= limit
        if it == 0 and np.array_equal(new_keep, keep):
            break
        if it == 0:
            log.info("bundle adjustment: %d of %d points beyond %.2f px dropped",
                     int((~new_keep).sum()), len(err), limit)
            keep = new_keep
    Ks_o, dists_o, R_cw, t_cw, R_wb, t_wb = _unpack(prob, x)
    T_wc_o = {c: inv_T(make_T(R_cw[c], t_cw[c])) for c in range(n_cameras)}
    T_wb_o = {f: make_T(R_wb[slot[f]], t_wb[slot[f]]) for f in frames}
    T_wb_o[ref_frame] = T_wb[ref_frame]
    return list(Ks_o), list(dists_o), T_wc_o, T_wb_o, err, keep


# ---- the board pipeline -------------------------------------------------------------
def _reference(detections: list[Detection], rig: Rig, options: CalibrationOptions) -> tuple[int, int]:
    """(reference frame, reference camera index) per the options (see the module doc)."""
    names = rig.names
    if options.reference_camera is not None:
        if options.reference_camera not in names:
            raise CalibrationError(f"reference camera {options.reference_camera!r} is not in the "
                                   f"rig (cameras: {', '.join(names)})")
        rc = names.index(options.reference_camera)
        mine = [d for d in detections if d.camera == rc]
        if options.reference_frame is not None:
            mine = [d for d in mine if d.frame == options.reference_frame]
            if not mine:
                raise CalibrationError(f"reference frame {options.reference_frame}: camera "
                                       f"{options.reference_camera} does not find the target in it")
        if not mine:
            raise CalibrationError(f"camera {options.reference_camera} never sees the target")
        return min(d.frame for d in mine), rc
    if options.reference_frame is not None:
        here = [d for d in detections if d.frame == options.reference_frame]
        if not here:
            raise CalibrationError(f"reference frame {options.reference_frame}: the target is not "
                                   "found in it by any camera")
    else:
        # of the frames that the most cameras see, the one with the most corners
        count: dict[int, int] = {}
        corners: dict[int, int] = {}
        for d in detections:
            count[d.frame] = count.get(d.frame, 0) + 1
            corners[d.frame] = corners.get(d.frame, 0) + len(d.ids)
        frame = min(count, key=lambda f: (-count[f], -corners[f], f))
        here = [d for d in detections if d.frame == frame]
    best = max(here, key=lambda d: (len(d.ids), -d.camera))
    return best.frame, best.camera


def rms_per_camera(detections: list[Detection], rig: Rig, T_wb: dict[int, np.ndarray],
                   target: Target) -> list[tuple[float, float, int]]:
    """Per camera (RMS px, max px, points) of ``detections`` under ``rig`` and board poses."""
    pts = target.points()
    out = []
    for c, cam in enumerate(rig.cameras):
        e = [np.linalg.norm(project_points(cam.K, cam.dist, cam.T_cam_world @ T_wb[d.frame],
                                           pts[d.ids]) - d.uv, axis=1)
             for d in detections if d.camera == c and d.frame in T_wb]
        e = np.concatenate(e) if e else np.zeros(0)
        out.append((float(np.sqrt(np.mean(e**2))) if len(e) else float("nan"),
                    float(e.max()) if len(e) else float("nan"), len(e)))
    return out


def origin_pixel(cam: Camera) -> tuple[float, float] | None:
    """Where the world origin appears in ``cam`` (None: behind it or outside the image)."""
    p_cam = cam.world_to_cam(np.zeros((1, 3)))
    if p_cam[0, 2] <= 0:
        return None
    uv = project_cam(cam.K, cam.dist, p_cam)[0]
    if not (-0.5 <= uv[0] <= cam.width - 0.5 and -0.5 <= uv[1] <= cam.height - 0.5):
        return None
    return (float(uv[0]), float(uv[1]))


def calibrate_boards(rig: Rig, detections: list[Detection], target: ChessboardTarget | CharucoTarget,
                     options: CalibrationOptions | None = None,
                     source: str = "video") -> CalibrationResult:
    """Intrinsics and extrinsics of every camera from board detections (see the module doc).

    ``source`` names the recording in error messages.
    """
    options = options or CalibrationOptions()
    if options.distortion not in DISTORTION_MODELS and options.distortion != "auto":
        raise CalibrationError(f"unknown distortion model {options.distortion!r} (known: "
                               f"{', '.join(DISTORTION_MODELS)}, auto)")
    names = rig.names
    n_cam = len(names)
    if not detections:
        raise CalibrationError(f"{source}: target ({target.describe()}) never found in any camera")
    for c in range(n_cam):
        if not any(d.camera == c for d in detections):
            raise CalibrationError(f"{source}: camera {names[c]} never sees the target "
                                   f"({target.describe()})")
    ref_frame, ref_cam = _reference(detections, rig, options)
    kept, rejected = select_views(detections, n_cam, options.max_views, keep_frames=[ref_frame])
    model = options.distortion
    if model == "auto":
        model = "none" if options.fix_intrinsics else select_distortion(rig, kept, target, options.min_views)
    fixed = None
    Ks, dists, obs, ambiguous = [], [], {}, set()
    for c, cam in enumerate(rig.cameras):
        views = [d for d in kept if d.camera == c]
        if len(views) < options.min_views:
            n_all = sum(d.camera == c for d in detections)
            raise CalibrationError(
                f"{source}: camera {cam.name}: target found in {len(views)} usable frames "
                f"({n_all} found, the rest blurred or repeated), need at least {options.min_views}")
        if options.fix_intrinsics:
            if not cam.calibrated:
                raise CalibrationError(f"camera {cam.name}: --fix-intrinsics needs K and dist in "
                                       "the input rig")
            fixed = (cam.K, cam.dist)
        K, dist, Ts, errs = calibrate_intrinsics(cam, views, target, model, fixed)
        limit = max(VIEW_RMS_MIN_PX, VIEW_RMS_REL * float(np.median(errs)))
        bad = [i for i, e in enumerate(errs) if e > limit and views[i].frame != ref_frame]
        if bad and len(views) - len(bad) >= options.min_views:
            log.info("camera %s: %d views with RMS > %.2f px dropped", cam.name, len(bad), limit)
            rejected["poor_fit"] = rejected.get("poor_fit", 0) + len(bad)
            drop = {(views[i].camera, views[i].frame) for i in bad}
            kept = [d for d in kept if (d.camera, d.frame) not in drop]
            views = [v for i, v in enumerate(views) if i not in set(bad)]
            K, dist, Ts, errs = calibrate_intrinsics(cam, views, target, model, fixed)
        log.info("camera %s: %d views, intrinsic RMS %.3f px, fx %.1f fy %.1f", cam.name,
                 len(views), float(np.sqrt(np.mean(errs**2))), K[0, 0], K[1, 1])
        Ks.append(K)
        dists.append(dist)
        for v, T in zip(views, Ts):
            obs[(c, v.frame)] = T
            if v.ambiguous:
                ambiguous.add((c, v.frame))
    if (ref_cam, ref_frame) not in obs:
        raise CalibrationError(f"reference frame {ref_frame}: its view in {names[ref_cam]} "
                               "was rejected")
    flip = board_flip(target)
    scale = float(np.ptp(target.points(), axis=0).max())
    T_world_ref = world_from_reference(options.floor)
    chain = chain_extrinsics(obs, ambiguous, n_cam, ref_frame, ref_cam, T_world_ref, flip, scale,
                             names)
    perm = target.flip_permutation() if isinstance(target, ChessboardTarget) else None
    used = []
    for d in kept:
        if chain.flipped.get((d.camera, d.frame), False):
            d = Detection(d.camera, d.frame, perm[d.ids], d.uv, d.sharpness, d.ambiguous)
        used.append(d)
    initial = rig.with_cameras([_cam_from_T(cam, Ks[c], dists[c], chain.T_world_cam[c])
                                for c, cam in enumerate(rig.cameras)])
    before = rms_per_camera(used, initial, chain.T_world_board, target)
    Ks, dists, T_wc, T_wb, err, keep = bundle_adjust(
        used, target, Ks, dists, chain.T_world_cam, chain.T_world_board, ref_frame, n_cam,
        model, options.fix_intrinsics)
    final = rig.with_cameras([_cam_from_T(cam, Ks[c], dists[c], T_wc[c])
                              for c, cam in enumerate(rig.cameras)])
    # reports over the points kept by the adjustment
    offs = np.cumsum([0] + [len(d.ids) for d in used])
    reports = []
    for c, cam in enumerate(final.cameras):
        e = np.concatenate([err[offs[i]:offs[i + 1]][keep[offs[i]:offs[i + 1]]]
                            for i, d in enumerate(used) if d.camera == c])
        frames_used = sum(1 for d in used if d.camera == c)
        reports.append(CameraReport(
            name=cam.name, frames_used=frames_used, points=len(e),
            rms_px=float(np.sqrt(np.mean(e**2))), max_px=float(e.max()),
            fx=cam.fx, fy=cam.fy, centre=tuple(float(v) for v in cam.t_world_cam),
            origin_px=origin_pixel(cam), rms_before_px=before[c][0]))
    world = {"kind": "floor" if options.floor else "board", "frame": int(ref_frame),
             "camera": names[ref_cam], "floor": bool(options.floor)}
    return CalibrationResult(final, initial, reports, world, T_wb, used, rejected, target,
                             distortion=None if options.fix_intrinsics else model)


# ---- the object method (the paper's section 2.3) ------------------------------------
#: Gaussian smoothing (px) of the colour image before its gradients are taken.
EDGE_SMOOTH_SIGMA = 1.0
#: Search half-ranges (px) along the edge normals, coarse to fine.
EDGE_SEARCH_PX = (12.0, 6.0, 3.0, 2.0)
#: Re-measure/solve rounds per search range at most, and the projected motion
#: (px) below which a range is done.
EDGE_ROUNDS = 6
EDGE_CONVERGED_PX = 0.005
#: Spacing (px) of samples along a projected ridge; samples this close (px)
#: to either end of it are left out (corners, where edges meet).
EDGE_SAMPLE_PX = 2.0
EDGE_END_PX = 4.0
#: Fewest edge samples for a fit (8 parameters).
MIN_EDGE_SAMPLES = 24
#: Extra margin (px) beyond the search range that must be clear of other ridges.
EDGE_CLEARANCE_PX = 2.5
#: Edge candidates along a normal: local maxima of at least this fraction of
#: the profile's maximum; colours are compared this far (px) on either side.
EDGE_PEAK_REL = 0.3
EDGE_COLOUR_PROBE_PX = 2.5
#: Step (px) of the profile sampled along the normal.
EDGE_STEP_PX = 0.5
#: A sample whose edge is weaker than this fraction of the median sample is dropped.
EDGE_MIN_REL = 0.25
#: Image border (px) inside which samples are kept.
EDGE_BORDER_PX = 4.0
#: An object fit whose RMS edge distance exceeds this (px) has failed.
OBJECT_FIT_MAX_PX = 1.0
#: Colour segmentation for the rough guess: cosine between a pixel's and a
#: face's colour vectors, brightness ratio range, smallest face region (px).
FACE_COLOR_COS = 0.985
#: Focal lengths (x image width) scanned for the rough guess.
GUESS_FOCAL_RANGE = (0.3, 4.0)
GUESS_FOCAL_STEPS = 40
FACE_BRIGHTNESS = (0.45, 1.5)
MIN_FACE_PX = 40


def _visible_facets(target: ObjectTarget, T_cam_obj: np.ndarray) -> np.ndarray:
    """(F,) bool: facets whose outward normal faces the camera."""
    R, t = T_cam_obj[:3, :3], T_cam_obj[:3, 3]
    V = np.asarray(target.vertices)
    out = np.zeros(len(target.facets), bool)
    for f, tris in enumerate(target.facets):
        p0 = R @ V[target.triangles[tris[0]][0]] + t
        out[f] = float(np.dot(R @ target.facet_normals[f], p0)) < 0
    return out


def _occluded(target: ObjectTarget, p_obj: np.ndarray, c_obj: np.ndarray,
              skip: set[int]) -> np.ndarray:
    """(N,) whether the segment camera -> point crosses a triangle (not in ``skip`` facets)."""
    V = np.asarray(target.vertices)
    d = p_obj - c_obj
    occ = np.zeros(len(p_obj), bool)
    for f, tris in enumerate(target.facets):
        if f in skip:
            continue
        for t in tris:
            a, b, c = V[target.triangles[t]]
            e1, e2 = b - a, c - a
            pv = np.cross(d, e2)
            det = pv @ e1
            ok = np.abs(det) > 1e-15
            inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
            tv = c_obj - a
            u = (pv @ tv) * inv
            q = np.cross(tv, e1)
            v = (d @ q) * inv
            s = (q @ e2) * inv
            occ |= ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (s > 1e-6) & (s < 1 - 1e-6)
    return occ


def edge_samples(target: ObjectTarget, K: np.ndarray, dist: np.ndarray, T_cam_obj: np.ndarray,
                 size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """3D sample points on the visible ridges and their edge ids: (N, 3) in the object frame, (N,)."""
    vis = _visible_facets(target, T_cam_obj)
    V = np.asarray(target.vertices)
    pts, eid = [], []
    for e, ((a, b), (fa, fb)) in enumerate(zip(target.edges, target.edge_facets)):
        if not ((fa >= 0 and vis[fa]) or (fb >= 0 and vis[fb])):
            continue
        P = np.stack([V[a], V[b]])
        uv = project_points(K, dist, T_cam_obj, P)
        length = float(np.linalg.norm(uv[1] - uv[0]))
        if length < 2 * EDGE_END_PX + EDGE_SAMPLE_PX:
            continue
        n = int(np.floor((length - 2 * EDGE_END_PX) / EDGE_SAMPLE_PX)) + 1
        s = (EDGE_END_PX + np.arange(n) * EDGE_SAMPLE_PX + 0.5 * (
            length - 2 * EDGE_END_PX - (n - 1) * EDGE_SAMPLE_PX)) / length
        pts.append(V[a][None] * (1 - s[:, None]) + V[b][None] * s[:, None])
        eid.append(np.full(n, e))
    if not pts:
        return np.zeros((0, 3)), np.zeros(0, int)
    P, E = np.concatenate(pts), np.concatenate(eid)
    if not target.convex:
        c_obj = inv_T(T_cam_obj)[:3, 3]
        keep = np.ones(len(P), bool)
        for e in np.unique(E):
            m = E == e
            skip = {int(f) for f in target.edge_facets[e] if f >= 0}
            keep[m] = ~_occluded(target, P[m], c_obj, skip)
        P, E = P[keep], E[keep]
    uv = project_points(K, dist, T_cam_obj, P)
    w, h = size
    inside = ((uv[:, 0] >= EDGE_BORDER_PX) & (uv[:, 0] <= w - 1 - EDGE_BORDER_PX)
              & (uv[:, 1] >= EDGE_BORDER_PX) & (uv[:, 1] <= h - 1 - EDGE_BORDER_PX))
    return P[inside], E[inside]


class EdgeImage:
    """Colour gradients of one view, for measuring edges along normals.

    ``image``: (H, W, 3) uint8 BGR. Gradients of the Gaussian-smoothed image,
    sampled with bicubic interpolation; the edge strength along a unit normal
    ``n`` is ``|(n . grad) I|`` over the colour channels.
    """

    def __init__(self, image: np.ndarray):
        import cv2

        img = image.astype(np.float32)
        if img.ndim == 2:
            img = img[:, :, None]
        sm = cv2.GaussianBlur(img, (0, 0), EDGE_SMOOTH_SIGMA)
        if sm.ndim == 2:
            sm = sm[:, :, None]
        self.smooth = sm
        self.gx = np.stack([cv2.Sobel(sm[:, :, c], cv2.CV_32F, 1, 0, ksize=1) / 2.0
                            for c in range(sm.shape[2])], axis=2)
        self.gy = np.stack([cv2.Sobel(sm[:, :, c], cv2.CV_32F, 0, 1, ksize=1) / 2.0
                            for c in range(sm.shape[2])], axis=2)

    @staticmethod
    def _remap(img, pu, pv, interp):
        import cv2

        out = cv2.remap(img, pu.astype(np.float32), pv.astype(np.float32), interp,
                        borderMode=cv2.BORDER_REPLICATE)
        return out[..., None] if out.ndim == pu.ndim else out

    def strength(self, uv: np.ndarray, n: np.ndarray, offsets: np.ndarray) -> np.ndarray:
        """(N, S) edge strength at ``uv + s n`` for s in ``offsets`` (S,)."""
        import cv2

        pu = uv[:, None, 0] + offsets[None, :] * n[:, None, 0]
        pv = uv[:, None, 1] + offsets[None, :] * n[:, None, 1]
        gx = self._remap(self.gx, pu, pv, cv2.INTER_CUBIC)
        gy = self._remap(self.gy, pu, pv, cv2.INTER_CUBIC)
        d = gx * n[:, None, None, 0] + gy * n[:, None, None, 1]
        return np.sqrt(np.sum(d.astype(np.float64) ** 2, axis=2))

    def colours(self, uv: np.ndarray, n: np.ndarray, offsets: np.ndarray) -> np.ndarray:
        """(N, S, C) smoothed colour at ``uv + s n``."""
        import cv2

        pu = uv[:, None, 0] + offsets[None, :] * n[:, None, 0]
        pv = uv[:, None, 1] + offsets[None, :] * n[:, None, 1]
        return self._remap(self.smooth, pu, pv, cv2.INTER_LINEAR).astype(np.float64)

    def measure(self, uv: np.ndarray, n: np.ndarray, search: float,
                side_colours: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Signed distance (N,) along ``n`` from ``uv`` to the edge within ``search`` px, and its strength.

        Candidates are the local maxima of the strength profile (at least
        :data:`EDGE_PEAK_REL` of its maximum); the one nearest ``uv`` is taken.
        ``side_colours``: (N, 2, C) the colours expected on the -n and +n
        sides (NaN: unknown, e.g. the background); a candidate whose sides do
        not match them is skipped. The peak is refined by a parabola through
        the logarithms of the three samples around it (exact for a Gaussian
        edge profile). Strength 0: no acceptable edge.
        """
        offs = np.arange(-search, search + 1e-9, EDGE_STEP_PX)
        g = self.strength(uv, n, offs)
        N, S = g.shape
        peak = np.zeros_like(g, bool)
        peak[:, 1:-1] = (g[:, 1:-1] > g[:, :-2]) & (g[:, 1:-1] >= g[:, 2:])
        peak &= g >= EDGE_PEAK_REL * g.max(axis=1, keepdims=True)
        if side_colours is not None:
            probe = np.array([-EDGE_COLOUR_PROBE_PX, EDGE_COLOUR_PROBE_PX])
            col = self.colours(uv, n, (offs[:, None] + probe[None, :]).ravel()).reshape(N, S, 2, -1)
            ok = np.ones((N, S), bool)
            for side in range(2):
                want = side_colours[:, side]                       # (N, C)
                known = ~np.isnan(want[:, 0])
                if not np.any(known):
                    continue
                ok[known] &= colour_match(col[known, :, side], want[known, None, :])
            peak &= ok
        dist = np.where(peak, np.abs(offs)[None, :], np.inf)
        k = np.argmin(dist, axis=1)
        found = np.isfinite(dist[np.arange(N), k])
        k = np.clip(k, 1, S - 2)
        rows = np.arange(N)
        lm, l0, lp = (np.log(np.maximum(g[rows, k + j], 1e-12)) for j in (-1, 0, 1))
        den = lm - 2 * l0 + lp
        delta = np.where(den < -1e-12, 0.5 * (lm - lp) / np.where(den < -1e-12, den, -1.0), 0.0)
        delta = np.clip(delta, -1.0, 1.0)
        return offs[k] + delta * EDGE_STEP_PX, np.where(found, g[rows, k], 0.0)


def colour_match(c: np.ndarray, want: np.ndarray) -> np.ndarray:
    """Whether colours ``c`` (..., C) look like ``want`` (..., C) under some shading.

    Same direction in colour space (cosine >= :data:`FACE_COLOR_COS`) and a
    brightness ratio within :data:`FACE_BRIGHTNESS`.
    """
    nc = np.linalg.norm(c, axis=-1)
    nw = np.linalg.norm(want, axis=-1)
    cos = np.sum(c * want, axis=-1) / np.maximum(nc * nw, 1e-9)
    ratio = nc / np.maximum(nw, 1e-9)
    return (cos >= FACE_COLOR_COS) & (ratio >= FACE_BRIGHTNESS[0]) & (ratio <= FACE_BRIGHTNESS[1])


def _side_colours(target: ObjectTarget, K, dist, T_cam_obj, P: np.ndarray, E: np.ndarray,
                  n: np.ndarray, uv: np.ndarray) -> np.ndarray | None:
    """(N, 2, 3) expected colours on the -n / +n side of each sample (NaN: background or unknown)."""
    if target.facet_colors is None:
        return None
    vis = _visible_facets(target, T_cam_obj)
    V = np.asarray(target.vertices)
    cols = np.asarray(target.facet_colors, float)
    out = np.full((len(P), 2, 3), np.nan)
    cent = np.array([V[list(lp)].mean(axis=0) if lp else V[target.triangles[tr[0]]].mean(axis=0)
                     for lp, tr in zip(target.facet_loops, target.facets)])
    for j in range(2):
        f = target.edge_facets[E, j]
        has = (f >= 0)
        has[has] &= vis[f[has]]
        if not np.any(has):
            continue
        # which side of the projected edge the facet lies on: step towards its centre
        inward = P[has] + 0.02 * (cent[f[has]] - P[has])
        side = np.sum((project_points(K, dist, T_cam_obj, inward) - uv[has]) * n[has], axis=1) > 0
        idx = np.nonzero(has)[0]
        out[idx, side.astype(int)] = cols[f[has]]
    return out


def _edge_normals(K, dist, T_cam_obj, P: np.ndarray, E: np.ndarray, target: ObjectTarget) -> np.ndarray:
    """(N, 2) unit image normals of the projected ridges at the samples."""
    V = np.asarray(target.vertices)
    a, b = target.edges[E, 0], target.edges[E, 1]
    d = V[b] - V[a]
    eps = 1e-4 * np.linalg.norm(d, axis=1, keepdims=True)
    u0 = project_points(K, dist, T_cam_obj, P - eps * d / np.linalg.norm(d, axis=1, keepdims=True))
    u1 = project_points(K, dist, T_cam_obj, P + eps * d / np.linalg.norm(d, axis=1, keepdims=True))
    t = u1 - u0
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
    return np.stack([-t[:, 1], t[:, 0]], axis=1)


def _clear_of_other_edges(uv: np.ndarray, n: np.ndarray, E: np.ndarray, target: ObjectTarget,
                          K, dist, T_cam_obj, reach: float) -> np.ndarray:
    """(N,) whether no other visible ridge crosses a sample's normal within ``reach`` px.

    Where two projected ridges run close together (near the corners where they
    meet, or an object face seen edge-on) the search along one normal would
    find the other edge; those samples are left out.
    """
    V = np.asarray(target.vertices)
    ids = np.unique(E)
    seg = project_points(K, dist, T_cam_obj, V[target.edges[ids].ravel()]).reshape(-1, 2, 2)
    a = seg[:, 0]                                     # (S, 2)
    d = seg[:, 1] - seg[:, 0]                         # (S, 2)
    # solve uv + s n = a + t d for every (sample, segment)
    den = n[:, None, 0] * (-d[None, :, 1]) - n[:, None, 1] * (-d[None, :, 0])
    w = a[None] - uv[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (w[..., 0] * (-d[None, :, 1]) - w[..., 1] * (-d[None, :, 0])) / den
        t = (n[:, None, 0] * w[..., 1] - n[:, None, 1] * w[..., 0]) / den
    hit = np.isfinite(s) & (np.abs(s) < reach) & (t >= -0.02) & (t <= 1.02)
    hit &= ids[None, :] != E[:, None]
    return ~np.any(hit, axis=1)


def _theta_to_camera(theta: np.ndarray, cx: float, cy: float) -> tuple[np.ndarray, np.ndarray]:
    """(8,) [fx, fy, rvec, tvec] -> K (3, 3), T_cam_obj (4, 4)."""
    K = np.array([[theta[0], 0, cx], [0, theta[1], cy], [0, 0, 1.0]])
    return K, make_T(exp_so3(theta[2:5]), theta[5:8])


def _camera_to_theta(K: np.ndarray, T_cam_obj: np.ndarray) -> np.ndarray:
    return np.concatenate([[K[0, 0], K[1, 1]], log_so3(T_cam_obj[:3, :3]), T_cam_obj[:3, 3]])


@dataclass
class ObjectFit:
    """Result of :func:`fit_object_camera` for one camera.

    Attributes:
        K: (3, 3); T_cam_obj: (4, 4); rms_px / max_px: edge distances at the end;
        points: edge samples used; P: (N, 3) samples (object frame); measured: (N, 2)
        the image edge points found; K0, T0: the rough start.
    """

    K: np.ndarray
    T_cam_obj: np.ndarray
    rms_px: float
    max_px: float
    points: int
    P: np.ndarray
    measured: np.ndarray
    K0: np.ndarray
    T0: np.ndarray


def fit_object_camera(image: np.ndarray, target: ObjectTarget, K0: np.ndarray, T0_cam_obj: np.ndarray,
                      dist: np.ndarray | None = None, name: str = "camera") -> ObjectFit:
    """Lowe's model-based fit of one view: fx, fy, R, t aligning the model ridges with image edges.

    ``K0``, ``T0_cam_obj``: the rough start (its principal point is kept);
    ``dist``: known lens distortion (default none). Iterates over
    :data:`EDGE_SEARCH_PX`: project the visible ridges, find the strongest
    edge along each sample's normal, solve the point-to-line least squares
    (soft-L1) for the 8 parameters, re-measure until the projection stops moving.
    """
    from scipy.optimize import least_squares

    dist = np.zeros(5) if dist is None else np.asarray(dist, float)
    h, w = image.shape[:2]
    edges = EdgeImage(image)
    cx, cy = float(K0[0, 2]), float(K0[1, 2])
    theta = _camera_to_theta(K0, T0_cam_obj)
    P = np.zeros((0, 3))
    m = np.zeros((0, 2))
    r = np.zeros(0)
    for search in EDGE_SEARCH_PX:
        for _ in range(EDGE_ROUNDS):
            K, T = _theta_to_camera(theta, cx, cy)
            P, E = edge_samples(target, K, dist, T, (w, h))
            if len(P) < MIN_EDGE_SAMPLES:
                raise CalibrationError(f"camera {name}: the object's ridges are not in view "
                                       f"({len(P)} edge samples)")
            uv = project_points(K, dist, T, P)
            n = _edge_normals(K, dist, T, P, E, target)
            # with known face colours a wrong nearby edge is recognised by its
            # colours; only the blur of ridges that meet must be kept clear of
            reach = (EDGE_CLEARANCE_PX if target.facet_colors is not None else search) + EDGE_CLEARANCE_PX
            clear = _clear_of_other_edges(uv, n, E, target, K, dist, T, reach)
            if clear.sum() < MIN_EDGE_SAMPLES:
                break  # ridges too close for this range: go on with a smaller one
            P, E, uv, n = P[clear], E[clear], uv[clear], n[clear]
            s, g = edges.measure(uv, n, search, _side_colours(target, K, dist, T, P, E, n, uv))
            good = g > 0
            if good.sum() < MIN_EDGE_SAMPLES:
                break
            good &= g >= EDGE_MIN_REL * np.median(g[good])
            P, uv, n, m = P[good], uv[good], n[good], uv[good] + s[good, None] * n[good]

            def resid(th, P=P, n=n, m=m):
                Kt, Tt = _theta_to_camera(th, cx, cy)
                return np.sum((m - project_points(Kt, dist, Tt, P)) * n, axis=1)

            sol = least_squares(resid, theta, method="trf", loss="soft_l1",
                                f_scale=ROBUST_SCALE_PX, x_scale="jac", xtol=1e-12, ftol=1e-12)
            K1, T1 = _theta_to_camera(sol.x, cx, cy)
            moved = float(np.abs(project_points(K1, dist, T1, P) - project_points(K, dist, T, P)).max())
            theta = sol.x
            r = sol.fun
            if moved < EDGE_CONVERGED_PX:
                break
    K, T = _theta_to_camera(theta, cx, cy)
    if len(r) == 0:
        raise CalibrationError(f"camera {name}: the object's ridges are too close together in the "
                               "image to be measured")
    rms = float(np.sqrt(np.mean(r**2)))
    if not np.isfinite(rms) or rms > OBJECT_FIT_MAX_PX or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CalibrationError(f"camera {name}: the object fit did not converge (RMS edge distance "
                               f"{rms:.2f} px); check the target's size or give a closer guess")
    return ObjectFit(K, T, rms, float(np.abs(r).max()), len(r), P, m, np.asarray(K0, float),
                     np.asarray(T0_cam_obj, float))


# ---- the rough guess for the object method ------------------------------------------
def face_regions(image: np.ndarray, target: ObjectTarget) -> dict[int, np.ndarray]:
    """Facet index -> (k, 2) image polygon of its coloured region (k = the facet's corners).

    Pixels are assigned to a facet by :func:`colour_match` against its colour;
    the largest connected region is kept and its outline simplified to as
    many corners as the facet has, ordered as a front-facing facet projects
    (negative shoelace area in image axes).
    """
    import cv2

    out: dict[int, np.ndarray] = {}
    if target.facet_colors is None:
        return out
    img = image.astype(np.float64)
    for f, col in enumerate(np.asarray(target.facet_colors, float)):
        k = len(target.facet_loops[f])
        if k < 3:
            continue
        mask = colour_match(img, col[None, None, :]).astype(np.uint8)
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
        n, lab, stats, _ = cv2.connectedComponentsWithStats(mask)
        if n <= 1:
            continue
        big = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        if stats[big, cv2.CC_STAT_AREA] < MIN_FACE_PX:
            continue
        contours, _ = cv2.findContours((lab == big).astype(np.uint8), cv2.RETR_EXTERNAL,
                                       cv2.CHAIN_APPROX_NONE)
        hull = cv2.convexHull(max(contours, key=cv2.contourArea))
        per = cv2.arcLength(hull, True)
        poly = None
        for eps in np.linspace(0.005, 0.15, 40):
            approx = cv2.approxPolyDP(hull, eps * per, True)
            if len(approx) == k:
                poly = approx.reshape(-1, 2).astype(float)
                break
            if len(approx) < k:
                break
        if poly is None:
            continue
        x, y = poly[:, 0], poly[:, 1]
        if np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) > 0:
            poly = poly[::-1]
        out[f] = poly
    return out


def _dlt(X: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(N, 3) world, (N, 2) image -> (3, 4) projection matrix (normalised DLT)."""
    mx, sx = x.mean(axis=0), np.sqrt(2) / max(np.mean(np.linalg.norm(x - x.mean(axis=0), axis=1)), 1e-9)
    mX, sX = X.mean(axis=0), np.sqrt(3) / max(np.mean(np.linalg.norm(X - X.mean(axis=0), axis=1)), 1e-9)
    Tx = np.array([[sx, 0, -sx * mx[0]], [0, sx, -sx * mx[1]], [0, 0, 1]])
    TX = np.diag([sX, sX, sX, 1.0])
    TX[:3, 3] = -sX * mX
    xn = (x - mx) * sx
    Xn = np.hstack([(X - mX) * sX, np.ones((len(X), 1))])
    A = []
    for (u, v), Xh in zip(xn, Xn):
        A.append(np.concatenate([Xh, np.zeros(4), -u * Xh]))
        A.append(np.concatenate([np.zeros(4), Xh, -v * Xh]))
    P = np.linalg.svd(np.array(A))[2][-1].reshape(3, 4)
    return np.linalg.inv(Tx) @ P @ TX


def object_rough_guess(image: np.ndarray, target: ObjectTarget, name: str = "camera"
                       ) -> tuple[np.ndarray, np.ndarray]:
    """A rough K (principal point at the image centre) and T_cam_obj from the coloured faces.

    The corners of the (up to three largest) face regions are matched to the
    model's in every cyclic order; the matching whose DLT reprojects best wins,
    then fx, fy, R, t are refined on the corners with the principal point fixed.
    """
    from itertools import product

    from scipy.optimize import least_squares

    if target.facet_colors is None:
        raise CalibrationError(f"camera {name}: the object target gives no face colours, so no "
                               "rough guess can be derived; give one (K, R_world_cam, t_world_cam "
                               "in the input rig) or add colors to the target file")
    regions = face_regions(image, target)
    if len(regions) < 2:
        raise CalibrationError(f"camera {name}: {len(regions)} of the object's coloured faces "
                               "found, the rough guess needs two (is the object in view?)")
    V = np.asarray(target.vertices)
    faces = sorted(regions, key=lambda f: -abs(_poly_area(regions[f])))[:3]
    best = (np.inf, None)
    for shifts in product(*[range(len(target.facet_loops[f])) for f in faces]):
        X = np.concatenate([V[list(target.facet_loops[f])] for f in faces])
        x = np.concatenate([np.roll(regions[f], -sh, axis=0) for f, sh in zip(faces, shifts)])
        P = _dlt(X, x)
        proj = (np.hstack([X, np.ones((len(X), 1))]) @ P.T)
        if np.any(proj[:, 2] * np.sign(proj[0, 2]) <= 0):
            continue
        err = float(np.sqrt(np.mean(np.sum((proj[:, :2] / proj[:, 2:] - x) ** 2, axis=1))))
        if err < best[0]:
            best = (err, (X, x, P))
    if best[1] is None:
        raise CalibrationError(f"camera {name}: no consistent match of the object's faces")
    X, x, _ = best[1]
    # The DLT's own intrinsics are poorly determined by a dozen corners; with
    # the principal point at the image centre, scan the focal length with PnP.
    h, w = image.shape[:2]
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    best_f = (np.inf, None)
    for f in np.geomspace(GUESS_FOCAL_RANGE[0], GUESS_FOCAL_RANGE[1], GUESS_FOCAL_STEPS) * w:
        K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
        T = _pnp(X, x, K)
        if T is None:
            continue
        err = float(np.sqrt(np.mean(np.sum((project_points(K, np.zeros(5), T, X) - x) ** 2, axis=1))))
        if err < best_f[0]:
            best_f = (err, (K, T))
    if best_f[1] is None:
        raise CalibrationError(f"camera {name}: no pose fits the object's faces")
    theta = _camera_to_theta(*best_f[1])

    def resid(th):
        Kt, Tt = _theta_to_camera(th, cx, cy)
        return (project_points(Kt, np.zeros(5), Tt, X) - x).ravel()

    sol = least_squares(resid, theta, loss="soft_l1", f_scale=2.0, x_scale="jac")
    K0, T0 = _theta_to_camera(sol.x, cx, cy)
    if not (K0[0, 0] > 0 and K0[1, 1] > 0 and T0[2, 3] > 0):
        K0, T0 = best_f[1]
    log.info("camera %s: rough guess from %d faces, corner RMS %.2f px, fx %.0f", name, len(faces),
             float(np.sqrt(np.mean(resid(_camera_to_theta(K0, T0)) ** 2))), K0[0, 0])
    return K0, T0


def _pnp(X: np.ndarray, x: np.ndarray, K: np.ndarray) -> np.ndarray | None:
    """T_cam_obj from 3D-2D matches with known K (OpenCV's iterative PnP), or None."""
    import cv2

    ok, rv, tv = cv2.solvePnP(X.astype(np.float64), x.astype(np.float64), K, np.zeros(5),
                              flags=cv2.SOLVEPNP_SQPNP)
    if not ok:
        return None
    T = make_T(cv2.Rodrigues(rv)[0], tv.ravel())
    if np.any((X @ T[:3, :3].T + T[:3, 3])[:, 2] <= 0):
        return None
    return T


def _poly_area(p: np.ndarray) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def calibrate_object(rig: Rig, views: Sequence[np.ndarray], target: ObjectTarget,
                     options: CalibrationOptions | None = None, frame: int = 0) -> CalibrationResult:
    """Every camera from one frame of a polyhedral object (the paper's method), world = object frame.

    ``views``: the frame's (H, W, 3) BGR views in rig order. A camera that the
    input rig already gives (K, R, t) starts from there and keeps its
    distortion; otherwise the rough start is derived from the image
    (:func:`object_rough_guess`, no distortion). Each camera is fitted on its
    own (:func:`fit_object_camera`).
    """
    options = options or CalibrationOptions()
    if len(views) != len(rig.cameras):
        raise CalibrationError(f"frame {frame}: {len(views)} views for {len(rig.cameras)} cameras")
    cams0, cams1, reports, edges = [], [], [], {}
    for cam, img in zip(rig.cameras, views):
        if img.shape[1] != cam.width or img.shape[0] != cam.height:
            raise CalibrationError(f"frame {frame}: view of {cam.name} is {img.shape[1]}x"
                                   f"{img.shape[0]}, the rig says {cam.width}x{cam.height}")
        if cam.calibrated:
            K0, T0, dist = np.array(cam.K), cam.T_cam_world, np.array(cam.dist)
            K0[0, 1] = 0.0
        else:
            K0, T0 = object_rough_guess(img, target, cam.name)
            dist = np.zeros(5)
        fit = fit_object_camera(img, target, K0, T0, dist, cam.name)
        c0 = _cam_from_T(cam, K0, dist, inv_T(T0))
        c1 = _cam_from_T(cam, fit.K, dist, inv_T(fit.T_cam_obj))
        cams0.append(c0)
        cams1.append(c1)
        edges[cam.name] = (fit.P, fit.measured)
        rms0 = _edge_rms(img, target, c0)
        reports.append(CameraReport(
            name=cam.name, frames_used=1, points=fit.points, rms_px=fit.rms_px, max_px=fit.max_px,
            fx=c1.fx, fy=c1.fy, centre=tuple(float(v) for v in c1.t_world_cam),
            origin_px=origin_pixel(c1), rms_before_px=rms0))
        log.info("camera %s: object fit RMS %.3f px over %d edge samples, fx %.1f fy %.1f",
                 cam.name, fit.rms_px, fit.points, c1.fx, c1.fy)
    world = {"kind": "object", "frame": int(frame), "camera": None, "floor": False}
    return CalibrationResult(rig.with_cameras(cams1), rig.with_cameras(cams0), reports, world,
                             {frame: np.eye(4)}, [], {}, target, edges)


def _edge_rms(image: np.ndarray, target: ObjectTarget, cam: Camera) -> float | None:
    """RMS distance (px) from the projected ridges to the nearest image edges (within a wide range)."""
    try:
        P, E = edge_samples(target, cam.K, cam.dist, cam.T_cam_world, cam.size)
        if len(P) == 0:
            return None
        uv = project_points(cam.K, cam.dist, cam.T_cam_world, P)
        n = _edge_normals(cam.K, cam.dist, cam.T_cam_world, P, E, target)
        s, g = EdgeImage(image).measure(uv, n, EDGE_SEARCH_PX[0])
        s = s[g > 0]
        return float(np.sqrt(np.mean(s**2))) if len(s) else None
    except (ValueError, np.linalg.LinAlgError):
        return None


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
