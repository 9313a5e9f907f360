"""Detection of chessboard and ChArUco calibration boards in single views.

:func:`detect_board` finds a board's corners in one view, puts them into the
target's own order (:func:`canonical_chessboard_order`), refines them to
sub-pixel accuracy and drops the ones their neighbours contradict
(:func:`consistent_corners`); :class:`BoardCollector` runs it over a stream of
frames. Also the ChArUco helpers, the :class:`Detection` record the rest of the
calibration works on, and the tolerances of the detection. OpenCV is imported
where it is used.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from .errors import CalibrationError
from .rig import Rig
from .targets import CharucoTarget, ChessboardTarget

# ---- tolerances and tuning constants ------------------------------------------------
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


# ---- the detection record -----------------------------------------------------------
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
