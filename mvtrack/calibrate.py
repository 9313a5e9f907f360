"""Camera calibration from a known target: options, results and the two pipelines.

Holds :class:`CalibrationOptions`, :class:`CalibrationResult`, view selection,
intrinsics, the chaining of extrinsics and the pipelines that turn board
detections (:func:`calibrate_boards`) or one frame of a polyhedral object
(:func:`calibrate_object`) into a calibrated rig. They build on flat sibling
modules: :mod:`mvtrack.boards` (board detection), :mod:`mvtrack.bundle` (the
joint bundle adjustment), :mod:`mvtrack.calibobject` (the paper's object
method); :mod:`mvtrack.calibreport` draws the overlays and prints the table.

Boards (the usual multi-view procedure):

1. :func:`~mvtrack.boards.detect_board` finds the corners in every view, puts them into the
   target's own order (:func:`~mvtrack.boards.canonical_chessboard_order`: mirrored and 180°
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
   board poses over all observations (:func:`~mvtrack.bundle.bundle_adjust`,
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
:func:`calibrate_object` fits every camera on its own from a single frame
(:func:`~mvtrack.calibobject.fit_object_camera`: the projected ridges of the
polyhedral model aligned with the image edges), from a rough start derived from
the image (:func:`~mvtrack.calibobject.object_rough_guess`) or taken from the
input rig. The world is the object frame.

Everything here is pure computation on arrays; reading videos and writing
files is the CLI's job (:mod:`mvtrack.cli.calibrate`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Iterable, Sequence

import numpy as np

from .boards import Detection
from .bundle import DEFAULT_DISTORTION, DISTORTION_MODELS, bundle_adjust, project_points
from .calibobject import _edge_rms, fit_object_camera, object_rough_guess
from .camera import Camera, project_cam
from .errors import CalibrationError
from .rig import Rig
from .rotations import inv_T, make_T, orthonormalize
from .targets import CharucoTarget, ChessboardTarget, ObjectTarget, Target

log = logging.getLogger(__name__)

# ---- tolerances and tuning constants ------------------------------------------------
#: Fewest accepted views per camera for its intrinsics.
MIN_VIEWS = 4
#: A view whose sharpness is below this fraction of its camera's median is blurred.
BLUR_REL = 0.55
#: Mean corner motion (px) below which a view repeats an accepted view of that camera.
DUPLICATE_PX = 2.0
#: Most views per camera kept for calibration (the most widely seen first).
MAX_VIEWS_PER_CAMERA = 40
#: Views whose RMS after their camera's intrinsic calibration exceeds
#: max(VIEW_RMS_MIN_PX, VIEW_RMS_REL x the camera's median view RMS) are
#: dropped before the joint adjustment (misdetections).
VIEW_RMS_MIN_PX = 0.5
VIEW_RMS_REL = 5.0
#: ``auto``: the model of these with the lowest Bayesian information criterion of the per-camera
#: intrinsic fits, summed over the rig (N ln(RSS / N) + k ln N, N residuals, k intrinsic parameters):
#: a term is estimated when the corners say it is there. Measured on the shipped sample (no lens
#: distortion, 19-21 views per camera of 320x240): k1k2p1p2 put the cameras' relative rotations
#: 0.03-0.10 deg and centres 5-7 mm off, no distortion 0.03-0.06 deg and 2-3 mm (auto picks none);
#: on the test ring's lenses (k1 -0.06 to -0.11, k2 up to 0.027) it picks k1, and on a simulated 6-camera
#: ring with k1 -0.25, k2 0.08 (`simulate --dist -0.25,0.08`) k1 too, the cameras' centres within 2-5 mm
#: and rotations within 0.2 deg of the truth (k1k2p1p2: 10-20 mm, 0.17-0.34 deg).
AUTO_DISTORTION = ("none", "k1", "k1k2", "k1k2p1p2")
#: Board flip resolution: the two candidates of a symmetric board's view must
#: differ by at least this factor in pose discrepancy to be told apart.
FLIP_MARGIN = 2.0


# ---- results ------------------------------------------------------------------------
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


# ---- small pose helpers -------------------------------------------------------------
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


# ---- the object method (the paper's section 2.3; the method: mvtrack.calibobject) ---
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
