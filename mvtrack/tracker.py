"""The per-frame tracking loop (paper sections 2.5-2.6, with Gauss-Newton, pyramid and priors).

For each frame pair (t, t+1):

1. render every view once at the pose of frame t (region + depth images);
2. back-project each foreground pixel (every ``2**level``-th pixel at level
   ``level``) to a model point on its part, with its frame-t grey level as
   reference (:func:`mvtrack.equations.extract_points`);
3. start from the pose of frame t moved by a damped constant-velocity
   prediction; coarse to fine over the image pyramid, several Gauss-Newton
   iterations per level: the model points move with the current estimate
   (no re-render), their warped residuals against the frame t+1 image and
   its gradients give one stacked least-squares system over all views
   (:mod:`mvtrack.equations`), robustly weighted (Huber / Tukey on a MAD
   scale), plus soft joint-angle limits; the damped solve
   (:mod:`mvtrack.solver`) gives the increment, integrated exactly;
4. check the frame (equations left, residual against the no-motion
   residual, solve conditioning) and stream it out with its status.

The images are undistorted onto the cameras' own ``K`` first, so everything
downstream is pinhole.

This module holds the tracker of one frame pair (:class:`TrackOptions`,
:class:`Tracker`, :class:`FrameResult`) and the loop's policy (the statuses a
frame is written with, when frames are lost, the motion prediction, the better
of two solves, pose jumps); :mod:`mvtrack.trackrun` runs the loop over a video
(:func:`mvtrack.trackrun.track`: the reader threads, the BLAS threads, the
summary).
"""

from __future__ import annotations

import logging
import time
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np
from numba import njit

from . import equations as eq
from .body import Body
from .camera import Camera
from .errors import InputError
from .imageops import MIN_LEVEL_SIDE, Undistorter, gradient_stack, half, level_camera, max_levels, to_grey
from .kinematics import Pose, increment_between, pose_from_world
from .robuststats import MAD_TO_SIGMA
from .solver import SolverOptions, check_system, solve_increment

log = logging.getLogger(__name__)

#: Smallest robust residual scale (grey levels): image noise and quantisation floor.
MIN_SIGMA = 2.0
#: Use every k-th residual for the robust scale (a median over ~1/k of the points is plenty).
SCALE_SUBSAMPLE = 3
#: Standard tuning constants of the robust functions (95 % efficiency at the normal).
ROBUST_K = {"huber": 1.345, "tukey": 4.685, "none": 1.0}
#: Largest rotation (rad) and translation (m) of one Gauss-Newton step; longer steps are scaled down.
MAX_STEP_ROT = 0.35
MAX_STEP_TRANS = 0.15
#: Stop iterating at a level when the step is below this (rad, or m).
CONVERGED_STEP = 2e-4
#: The template term is on by default (``TrackOptions.template`` None) at this frame rate or more.
#: Measured with the re-fits (docs/robustness.md, Session 15): on the 56 harness runs (punches, kicks,
#: spins, a cartwheel at 60-120 frames/s, lossless and lossy; a walk at 30) it took the mean joint
#: error from 14.64 to 13.56 mm (13.62 at this rule, the walk without it); on pitches at 30 frames/s, where the hand moves half a metre a frame, it measured
#: worse in three of four runs (the shipped sample 15.8 -> 34.0 mm; the harness's pitch30 8.6 ->
#: 13.1), and on the same pitch at 60 frames/s the same (5.30 -> 5.24). (Between 30 and 60 frames/s
#: nothing was measured: 50, the PAL rate, counts as fast.)
TEMPLATE_MIN_FPS = 50.0
#: Soft joint limits: largest rotation (rad) of a part relative to its parent, by part name
#: prefix (the default body's parts; other bodies' parts are unlimited).
JOINT_MAX_ANGLE = {"head": np.deg2rad(90), "chest": np.deg2rad(75), "waist": np.deg2rad(75),
                   "forearm": np.deg2rad(165), "shin": np.deg2rad(165), "thigh": np.deg2rad(140)}
#: Weight of a joint-limit violation relative to the mean data diagonal of the rotation columns.
JOINT_LIMIT_WEIGHT = 1.0
#: A frame is 'lost' when fewer equations than this remain (body out of view).
MIN_EQUATIONS = 50
#: A frame is 'diverged' when its final residual exceeds this factor times the residual
#: with no motion at all (and the noise floor).
DIVERGE_RATIO = 2.0
#: A frame is 'lost' when its final residual exceeds this factor times the median final
#: residual of the recent good frames (the model no longer explains the images).
LOST_RESIDUAL_RATIO = 3.0
#: Floor (grey levels) of that reference: a noise-free or static stretch must not make the
#: first frames of a movement look lost (good frames on textured video sit at 5-20).
LOST_RESIDUAL_FLOOR = 8.0
#: Good frames whose residuals form that reference.
RESIDUAL_HISTORY = 30
#: Damping of the per-part, per-view brightness gain and offset (fraction of their diagonal);
#: 0 = off, the default: measured worse on the simulated pitch and arm lift (31.9 -> 29.9..46.7 mm).
PHOTOMETRIC_PRIOR = 0.0
#: Damped-velocity factor of the motion prediction (measured; see README).
PREDICT_DAMPING = 0.7
#: Flags of a frame whose change of pose may be no motion to go on with: a re-fit's (``refit``)
#: holds its correction of the estimate as well as the motion the flow missed, a jump's
#: (``pose_jump``, even where the silhouettes then confirmed the jumped pose) may be a wrong
#: solution. The next frame is solved twice, from the motion prediction and from the pose itself,
#: and the better solve is kept (:func:`better_solve`; flag ``unpredicted`` where it is the second).
#: Measured (docs/robustness.md, Session 13): a punch without a clip, where a re-fit at frame 98
#: restored the arms and the correction, predicted on, started 6 jumps in a row that carried a hand
#: 0.55 m off: 29.3 -> 15.7 mm. Never predicting after such a frame was no rule: the paper 3.3
#: pitch 8.1 -> 31.9 mm (there, it seems, the whip's re-fits catch up with motion to be continued).
SOLVE_BOTH_AFTER = frozenset({"refit", "pose_jump"})
#: A pose jump (the frame is 'diverged'): motion within one frame faster than a human body moves:
#: root speed (m/s), and rotation speed (rad/s) of the root or of any part relative to its parent
#: (fast kicks and punches: hands and feet 10-12 m/s, knee and elbow extension about 35 rad/s).
MAX_ROOT_SPEED = 12.0
MAX_ROTATION_SPEED = 60.0
#: A view whose grey levels (every 4th pixel) have a standard deviation below this is blank (a
#: camera that went black or white); it is left out of the frame pairs it is in, flagged.
BLANK_STD = 2.0

STATUS_OK, STATUS_LOST, STATUS_DIVERGED = "ok", "lost", "diverged"
#: Written for a frame the tracker carries on from as ok whose silhouettes stayed below the re-fit
#: acceptance bound (flag ``silhouette_mismatch``, :meth:`mvtrack.keyframes.KeyFrames.check`): the
#: images say it is wrong somewhere, and no re-fit could say where.
STATUS_DEGRADED = "degraded"
#: The flag that makes an ok frame be written ``degraded``.
FLAG_MISMATCH = "silhouette_mismatch"


def written_status(status: str, flags) -> str:
    """The status a frame is written with: ``degraded`` for an ok frame flagged ``silhouette_mismatch``."""
    return STATUS_DEGRADED if status == STATUS_OK and FLAG_MISMATCH in flags else status


def policy_status(status: str) -> str:
    """The status the tracker continued with, from a written one (``degraded`` -> ``ok``; resume)."""
    return STATUS_OK if status == STATUS_DEGRADED else status


@dataclass(frozen=True)
class TrackOptions:
    """Settings of :func:`track` (defaults chosen by measurement on simulated sequences).

    Attributes:
        iterations: Gauss-Newton iterations per pyramid level.
        levels: pyramid levels (1 = full resolution only); capped by the view size.
        robust: ``huber`` | ``tukey`` | ``none``.
        robust_k: threshold of the robust function in units of the MAD scale
            (None: the standard constant of the function).
        per_part_scale: one robust scale per part (a fast limb's residuals are
            not discounted against a still torso's).
        photometric: > 0 estimates a brightness gain and offset per part and view
            with the motion (shading, exposure), damped by this fraction of their
            diagonal; 0 = the paper's plain brightness constancy.
        visibility: drop points that the model itself occludes at the current
            estimate: one region render of the views per level (the
            ``visibility_levels`` finest) used as an occlusion mask; the points
            stay those of the frame's render. Measured: the 300-frame bench walk
            9.2 -> 3.1 mm mean joint error (distal markers 56 -> 6 mm), about
            0.25 ms per view.
        coarse_extra_iterations: further iterations on each level but the finest
            (cheap: a level has a quarter of the points of the next finer one).
        predict: start each frame from a damped constant-velocity prediction.
        predict_damping: fraction of the last frame's motion predicted.
        joint_limits: soft limits on each part's rotation from its parent.
        boundary_weight: static weight of pixels on region boundaries.
        max_points: cap on model points per view and level (random subset; 0 = all).
        solver: damping of the solve.
        backend: renderer backend (``numba``, ``pyrender``, ...).
        seed: for the point subsets.
        silhouette: the silhouette term (:mod:`mvtrack.anchors`; needs background models).
        silhouette_weight: information of one model outline point relative to an
            average flow point of the same iteration.
        template: the template term (each part's appearance at the last key frame); None (the
            default): on when the rig's frame rate is at least :data:`TEMPLATE_MIN_FPS`
            (:func:`resolve_template`, applied by :func:`mvtrack.trackrun.track`; a :class:`Tracker`
            made directly takes None as off).
        template_weight: weight of a template point relative to a flow point.
        refit: key-frame re-fits (:mod:`mvtrack.keyframes`) when the silhouettes
            degrade or a frame is not ok; a successful re-fit recovers a lost track.
        edges: the edge term (the model's outline against the image's Canny edges; needs no
            background model).
        edge_weight: information of one outline point against the edges relative to an
            average flow point of the same iteration.
        lossy_video: the video is lossy (the default: real video is compressed): the foreground
            masks of its colour views drop the halo that subsampled chroma and ringing leave beside
            the subject's outline (:func:`mvtrack.silhouette.suppress_halo`) and tolerate the
            ringing of the background's sharp edges a pixel away from where its model has it (with
            ``inter_frame_video``); on lossless or grey video both only thin motion-blurred limbs
            and texture next to strong contrast.
            ``mvtrack track`` sets it from the video's codec
            (:attr:`mvtrack.video.VideoSource.lossless`).
        inter_frame_video: the lossy video is coded with inter-frame prediction (the default: H.264,
            MPEG-4 part 2, as most real video is), so a static background's sharp edges ring
            differently from frame to frame and from a clip encoded apart: its colour views' masks
            tolerate a background one pixel off (:data:`mvtrack.silhouette.INTER_FRAME_SHIFT_PX`).
            Motion JPEG repeats a static background's artefacts; there the tolerance measured worse
            (docs/robustness.md, Session 12). ``mvtrack track`` sets it from the video's codec
            (:attr:`mvtrack.video.VideoSource.intra_only`).
        downscale: halve the views this many times before tracking (0: full resolution): the whole
            tracker (renders, masks, pyramids, re-fits) works on the halved views and their cameras
            (:class:`mvtrack.imageops.Undistorter`); 6 views of 640x480 at 1: 1.4-1.8x faster.
        fill_holes: learn the background behind the subject where it leaves a background hole
            (:mod:`mvtrack.holefill`; on by default since session 8: without a background clip it
            lowered the harness recordings' errors and took the 3000-frame sequence from 33.8 to
            12.1 mm, docs/robustness.md; a resumed run learns it again from ``resume_history``,
            see :func:`track`).
    """

    iterations: int = 3
    levels: int = 3
    robust: str = "huber"
    robust_k: float | None = None
    per_part_scale: bool = True
    photometric: float = PHOTOMETRIC_PRIOR
    visibility: bool = True
    visibility_levels: int = 1
    coarse_extra_iterations: int = 0
    predict: bool = True
    predict_damping: float = PREDICT_DAMPING
    joint_limits: bool = True
    boundary_weight: float = 0.3
    max_points: int = 0
    solver: SolverOptions = field(default_factory=SolverOptions)
    backend: str = "numba"
    seed: int = 0
    # absolute terms and key frames (issue 10; mvtrack.anchors, mvtrack.keyframes)
    silhouette: bool = False
    silhouette_weight: float = 1.0
    template: bool | None = None
    template_weight: float = 0.5
    refit: bool = True
    edges: bool = False
    edge_weight: float = 1.0
    lossy_video: bool = True
    inter_frame_video: bool = True
    fill_holes: bool = True
    downscale: int = 0

    def __post_init__(self):
        if self.iterations < 1:
            raise InputError(f"iterations: expected at least 1, got {self.iterations}")
        if self.levels < 1:
            raise InputError(f"levels: expected at least 1, got {self.levels}")
        if not (isinstance(self.downscale, int) and self.downscale >= 0):
            raise InputError(f"downscale: expected a non-negative integer, got {self.downscale!r}")
        if self.robust not in eq.ROBUST_KINDS:
            raise InputError(f"robust: expected one of {', '.join(eq.ROBUST_KINDS)}, got {self.robust!r}")
        for name in ("silhouette_weight", "template_weight", "edge_weight"):
            if not getattr(self, name) >= 0:
                raise InputError(f"{name}: expected a non-negative weight, got {getattr(self, name)}")


def resolve_template(options: TrackOptions, fps: float) -> TrackOptions:
    """``options`` with ``template`` decided: as given, or (None) on at :data:`TEMPLATE_MIN_FPS`
    frames/s or more."""
    if options.template is not None:
        return options
    return replace(options, template=bool(float(fps) >= TEMPLATE_MIN_FPS))


@dataclass
class FrameResult:
    """What the solve of one frame reports (written as extra keys of the pose line)."""

    status: str
    residual: float           # RMS warped residual at the final pose (grey levels, level 0)
    residual_start: float     # ... with no motion (frame difference on the model)
    n_equations: int          # equations at level 0 at the final pose
    iterations: int           # Gauss-Newton iterations over all levels
    cond: float               # condition number of the data (last solve, Jacobi-scaled)
    flags: list
    timings: dict             # ms: render, build, solve (gradients and io added by track)
    terms: dict = field(default_factory=dict)  # absolute terms at the final pose (mvtrack.anchors)

    def extra(self) -> dict:
        def num(v):  # JSON has no NaN: a residual without equations is null
            return round(float(v), 4) if np.isfinite(v) else None

        return {"residual": num(self.residual), "residual_start": num(self.residual_start),
                "n_equations": self.n_equations, "iterations": self.iterations,
                "cond": float(f"{self.cond:.4g}") if np.isfinite(self.cond) else None,
                "flags": list(self.flags),
                "timings": {k: round(v, 3) for k, v in self.timings.items()},
                **({"terms": self.terms} if self.terms else {})}


#: A background whose channels differ by at most this (grey levels) at 99 % of its pixels is grey (a
#: monochrome camera's video, stored as colour: JPEG's colour conversion leaves 2 levels; a colour
#: camera's noise alone more).
GREY_SPREAD = 4.0


def _has_colour(background) -> bool:
    """Whether a background model has colour (a grey video's views have equal channels)."""
    m = np.asarray(background.mean, np.float32)
    if m.ndim != 3 or m.shape[2] != 3:
        return False
    spread = np.maximum(np.abs(m[..., 0] - m[..., 1]), np.abs(m[..., 1] - m[..., 2]))[::2, ::2]
    return float(np.percentile(spread, 99)) > GREY_SPREAD


# ---------------------------------------------------------------------------
# fast pose arithmetic (vectorised versions of kinematics.apply_increment / FK)


@njit(cache=True, nogil=True)
def _fk_kernel(R_local, t_root, parent, offsets, out):
    """Forward kinematics (parents before children): (P,3,3), (3,) -> out (P,4,4) T_world_part."""
    P = R_local.shape[0]
    for j in range(P):
        p = parent[j]
        for a in range(3):
            out[j, 3, a] = 0.0
        out[j, 3, 3] = 1.0
        if p < 0:
            for a in range(3):
                for b in range(3):
                    out[j, a, b] = R_local[j, a, b]
                out[j, a, 3] = t_root[a]
        else:
            for a in range(3):
                for b in range(3):
                    out[j, a, b] = (out[p, a, 0] * R_local[j, 0, b] + out[p, a, 1] * R_local[j, 1, b]
                                    + out[p, a, 2] * R_local[j, 2, b])
                out[j, a, 3] = (out[p, a, 0] * offsets[j, 0] + out[p, a, 1] * offsets[j, 1]
                                + out[p, a, 2] * offsets[j, 2] + out[p, a, 3])


@njit(cache=True, nogil=True)
def part_robust_scales(r, part, P, k, mad_to_sigma, min_sigma):
    """(P,) robust thresholds ``k * max(mad_to_sigma * median|r|, min_sigma)`` of each part's residuals.

    Args:
        r: (N,) residuals (non-finite ones are left out).
        part: (N,) int part of each residual.
        P: number of parts; a part without residuals gets ``k * min_sigma``.

    The values of the numpy formulation bit for bit (tested): one sort of the keys
    ``part * 1e4 + min(|r|, 9999)`` and each part's middle key less ``part * 1e4``; here each part's
    middle value is selected on its own (the key's rounding is monotonic, so the middle key is the
    middle value's key).
    """
    counts = np.zeros(P, np.int64)
    for i in range(r.size):
        if np.isfinite(r[i]):
            counts[part[i]] += 1
    starts = np.zeros(P + 1, np.int64)
    for j in range(P):
        starts[j + 1] = starts[j] + counts[j]
    vals = np.empty(starts[P])
    fill = starts[:P].copy()
    for i in range(r.size):
        x = r[i]
        if np.isfinite(x):
            j = part[i]
            vals[fill[j]] = min(abs(x), 9999.0)
            fill[j] += 1
    out = np.empty(P)
    for j in range(P):
        n = counts[j]
        if n == 0:
            out[j] = k * min_sigma
            continue
        seg = np.sort(vals[starts[j]:starts[j + 1]])
        off = j * 1e4
        med = (off + seg[n // 2]) - off
        out[j] = k * max(mad_to_sigma * med, min_sigma)
    return out


class PoseMath:
    """Vectorised increment integration and forward kinematics for one body.

    Equal to :func:`mvtrack.kinematics.apply_increment` and
    :func:`forward_kinematics` (tested) without the per-part Python work.
    """

    def __init__(self, body: Body):
        self.body = body
        cols = eq.Columns(body)
        self.col_part = cols.part
        self.col_code = cols.code
        self.P = len(body.parts)
        self.root = int(np.flatnonzero(body.parent_index < 0)[0])
        self.parent = np.ascontiguousarray(body.parent_index, dtype=np.int64)
        self.offsets = np.ascontiguousarray(body.joint_offsets, dtype=float)
        if np.any(self.parent >= np.arange(self.P)):
            raise InputError("body parts must be listed parents first")

    def apply(self, pose: Pose, delta: np.ndarray) -> Pose:
        V = np.zeros((self.P, 6))
        V[self.col_part, self.col_code] = delta
        w = V[:, 3:]
        th = np.linalg.norm(w, axis=1)
        small = th < 1e-8
        ths = np.where(small, 1.0, th)
        a = np.where(small, 1.0 - th**2 / 6, np.sin(ths) / ths)
        b = np.where(small, 0.5 - th**2 / 24, (1 - np.cos(ths)) / ths**2)
        Kx = np.zeros((self.P, 3, 3))
        Kx[:, 0, 1], Kx[:, 0, 2], Kx[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
        Kx[:, 1, 0], Kx[:, 2, 0], Kx[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
        E = np.eye(3) + a[:, None, None] * Kx + b[:, None, None] * (Kx @ Kx)
        t = pose.t_root + pose.R_local[self.root] @ V[self.root, :3]
        return Pose(pose.R_local @ E, t)

    def fk(self, pose: Pose) -> np.ndarray:
        """(P, 4, 4) T_world_part (a new array)."""
        out = np.empty((self.P, 4, 4))
        _fk_kernel(np.ascontiguousarray(pose.R_local), np.ascontiguousarray(pose.t_root, dtype=float),
                   self.parent, self.offsets, out)
        return out

    @staticmethod
    def orthonormalize(pose: Pose) -> Pose:
        U, _, Vt = np.linalg.svd(pose.R_local)
        D = np.ones((len(U), 3))
        D[:, 2] = np.sign(np.linalg.det(U @ Vt))
        return Pose((U * D[:, None, :]) @ Vt, pose.t_root.copy())


# ---------------------------------------------------------------------------
# per-view image state


class ViewImages:
    """The pyramid of one view's frame: per level an interleaved (h, w, 3) float32 stack."""

    def __init__(self, camera: Camera, levels: int, level_cameras: list[Camera] | None = None):
        self.cameras = level_cameras if level_cameras is not None else \
            [level_camera(camera, lev) for lev in range(levels)]
        self.stacks = [np.zeros((c.height, c.width, 3), np.float32) for c in self.cameras]
        self.std = 0.0

    def fill(self, grey: np.ndarray) -> None:
        img = grey
        self.std = float(np.asarray(grey)[::4, ::4].std())  # blank-view check (Tracker.check_views)
        for lev, st in enumerate(self.stacks):
            if lev > 0:
                img = half(img)
            gradient_stack(img, st)


class Tracker:
    """Frame-to-frame solver for one body and a set of (undistorted, pinhole) cameras.

    Args:
        body: the body model.
        cameras: the rig's cameras (distortion allowed: views are undistorted).
        options: :class:`TrackOptions`.
        renderer: object with ``render_all(T_world_part) -> [(labels, depth)]`` for
            the pinhole cameras; default :class:`mvtrack.render.Renderer`.
    """

    def __init__(self, body: Body, cameras, options: TrackOptions = TrackOptions(), renderer=None,
                 backgrounds=None):
        self.body = body
        self.options = options
        for c in cameras:
            w, h = c.size
            if min(w, h) >> options.downscale < MIN_LEVEL_SIDE:
                raise InputError(f"camera {c.name}: views of {w}x{h} cannot be halved {options.downscale} "
                                 f"times (downscale; at least {MIN_LEVEL_SIDE} pixels a side must remain)")
        self.undistort = [Undistorter(c, options.downscale) for c in cameras]
        self.cameras = [u.camera for u in self.undistort]
        for c in self.cameras:
            if abs(float(c.K[0, 1])) > 1e-9:
                raise InputError(f"camera {c.name}: a skewed K (K[0,1] = {float(c.K[0, 1])}) is not supported")
        self.levels = min(options.levels, min(max_levels(c.size) for c in self.cameras))
        if self.levels < options.levels:
            log.info("track: %d pyramid levels (views too small for %d)", self.levels, options.levels)
        self.cols = eq.Columns(body)
        self.math = PoseMath(body)
        if renderer is None:
            from .render import Renderer

            renderer = Renderer(body, self.cameras, backend=options.backend)
        self.renderer = renderer
        self.images = [[ViewImages(c, self.levels) for c in self.cameras] for _ in range(2)]
        self._level_cameras = [im.cameras for im in self.images[0]]
        #: pyramid buffers the solve is done with, for the reader to fill again (rather than fresh arrays
        #: every frame, each a round of page faults and zeroing)
        self._spare: deque = deque()
        self._cur = 0
        self.bufs = [[eq.PointBuffer(c.size, 2**lev, len(body.parts)) for lev in range(self.levels)]
                     for c in self.cameras]
        self.resid = [[np.zeros(len(b.ref)) for b in vb] for vb in self.bufs]
        self.ne = eq.NormalEquations(len(body.parts), self.cols.n)
        self.T_cam_world = [c.T_cam_world for c in self.cameras]
        self.T_world_cam = [c.T_world_cam for c in self.cameras]
        self.kind = eq.ROBUST_KINDS[options.robust]
        self.robust_k = options.robust_k if options.robust_k is not None else ROBUST_K[options.robust]
        self.rng = np.random.default_rng(options.seed)
        self._limits = self._joint_limit_table()
        #: views left out of the current frame pair (index -> why) and their flags; see check_views
        self.skip: dict[int, str] = {}
        self.view_flags: set[str] = set()
        #: views frozen in the last frame pair: their reference image is a stale repeat
        self.stale: set[int] = set()
        #: the absolute terms (issue 10), None when all are off
        self.anchors = None
        if options.silhouette or bool(options.template) or options.refit or options.edges:
            from .anchors import Anchors, CachedRenderer
            from .foreground import foreground_models
            from .silhouette import INTER_FRAME_SHIFT_PX, SilhouetteOptions

            # the halo of lossy colour video (a grey view has no chroma to bleed), and the ringing of
            # inter-frame codecs on the background's edges (SilhouetteOptions.shift_px)
            lossy = SilhouetteOptions(shift_px=INTER_FRAME_SHIFT_PX if options.inter_frame_video else 0)
            fg = None if backgrounds is None else foreground_models(
                backgrounds, self.undistort, [lossy if options.lossy_video and _has_colour(b)
                                              else SilhouetteOptions(edge_fraction=0.0)
                                              for b in backgrounds])
            self.renderer = CachedRenderer(self.renderer)  # renders at one pose are shared by the terms
            self.anchors = Anchors(self.cameras, self.levels, len(body.parts), self.cols.active,
                                   options.silhouette_weight if options.silhouette else 0.0,
                                   options.template_weight if options.template else 0.0, fg,
                                   masks=options.refit, renderer=self.renderer,
                                   edge_weight=options.edge_weight if options.edges else 0.0)
        #: the key-frame policy (silhouette checks, re-fits, template refreshes); set by track()
        self.keyframes = None

    # ---- images ----------------------------------------------------------------
    def prepare(self, views) -> list[np.ndarray]:
        """A frame's views -> undistorted float32 grey images (thread-safe; no tracker state)."""
        if len(views) != len(self.cameras):
            raise InputError(f"expected {len(self.cameras)} views per frame, got {len(views)}")
        return [und(to_grey(view)) for view, und in zip(views, self.undistort)]

    def prepare_frame(self, views, index: int | None = None):
        """A frame's views -> (per view :class:`ViewImages`, the absolute terms' data) (thread-safe:
        the pyramids are built in the reader thread beside the solve, into buffers the solve has handed
        back or new ones; no other tracker state).
        ``index``: the run frame (0: the first; see :meth:`mvtrack.anchors.Anchors.prepare`)."""
        if self.anchors is None or not self.anchors.needs_colour:
            return self._pyramids(self.prepare(views)), None
        if len(views) != len(self.cameras):
            raise InputError(f"expected {len(self.cameras)} views per frame, got {len(views)}")
        und = [u(v) for v, u in zip(views, self.undistort)]
        return self._pyramids([to_grey(v) for v in und]), self.anchors.prepare(und, index)

    def _pyramids(self, greys) -> list[ViewImages]:
        try:
            out = self._spare.pop()      # (a deque's pop and append are atomic: reader and solve threads)
        except IndexError:
            out = [ViewImages(c, self.levels, lc) for c, lc in zip(self.cameras, self._level_cameras)]
        for im, grey in zip(out, greys):
            im.fill(grey)
        return out

    def register_templates_from(self, views, T_world_part: np.ndarray, frame: int | None = None) -> None:
        """Register the templates from one frame's views (as recorded) at its written pose, as the
        solve of the frame after it would have (a resumed run: :func:`track`'s ``resume_template``)."""
        images, _ = self.prepare_frame(views)
        T_ref = self.math.fk(pose_from_world(self.body, np.asarray(T_world_part, float)))
        self.anchors.register_templates(T_ref, self.renderer.render_all(T_ref), images, frame)

    def load_frame(self, prepared) -> None:
        """Take what :meth:`prepare_frame` gave as the 'next' frame."""
        images, aux = prepared
        done = self.images[1 - self._cur]   # the frame before the reference: no longer read
        self.images[1 - self._cur] = images
        self._spare.append(done)
        if self.anchors is not None:
            self.anchors.load(aux)

    def load_grey(self, greys) -> None:
        """Pyramid a frame's prepared grey views into the 'next' buffer."""
        nxt = self.images[1 - self._cur]
        for vi, grey in enumerate(greys):
            nxt[vi].fill(grey)

    def load(self, views) -> None:
        """Undistort and pyramid a frame's views into the 'next' buffer."""
        self.load_grey(self.prepare(views))

    def check_views(self) -> dict[int, str]:
        """Find the views unusable for the current frame pair (sets ``skip`` and ``view_flags``).

        A view is ``blank`` when its reference or next image is flat (a camera that went
        black), ``frozen`` when its image did not change at all while other views did (a
        stalled camera repeating its frame), ``stale`` in the first pair after it was frozen
        (its reference image is the repeat, not the reference frame's). Frames whose views are
        all unchanged are flagged ``duplicate_frame`` (a still scene, or a capture that repeated
        the whole frame).
        """
        ref, nxt = self.ref_images, self.next_images
        skip = {vi: "blank" for vi in range(len(ref)) if ref[vi].std < BLANK_STD or nxt[vi].std < BLANK_STD}
        # a sparse comparison settles the usual case (the views differ) cheaply
        same = [vi for vi in range(len(ref)) if vi not in skip
                and np.array_equal(ref[vi].stacks[0][::7, ::7, 0], nxt[vi].stacks[0][::7, ::7, 0])
                and np.array_equal(ref[vi].stacks[0][:, :, 0], nxt[vi].stacks[0][:, :, 0])]
        flags = set()
        if same and len(same) == len(ref) - len(skip):
            flags.add("duplicate_frame")
        else:
            skip.update({vi: "frozen" for vi in same})
        skip.update({vi: "stale" for vi in self.stale if vi not in skip})
        self.stale = {vi for vi, why in skip.items() if why == "frozen"}
        self.skip = skip
        self.view_flags = flags | {f"{why}:{self.cameras[vi].name}" for vi, why in skip.items()}
        return skip

    def advance(self) -> None:
        """The 'next' frame becomes the reference frame."""
        self._cur = 1 - self._cur
        if self.anchors is not None:
            self.anchors.advance()

    @property
    def ref_images(self) -> list[ViewImages]:
        return self.images[self._cur]

    @property
    def next_images(self) -> list[ViewImages]:
        return self.images[1 - self._cur]

    # ---- priors ----------------------------------------------------------------
    def _joint_limit_table(self) -> list[tuple[int, float, np.ndarray, np.ndarray]]:
        out = []
        for j, part in enumerate(self.body.parts):
            if self.body.parent_index[j] < 0 or not part.dof:
                continue
            for prefix, lim in JOINT_MAX_ANGLE.items():
                if part.name.startswith(prefix):
                    sl = self.body.layout.part_slice(j)
                    codes = self.cols.code[sl] - 3
                    out.append((j, float(lim), np.arange(sl.start, sl.stop), codes))
        return out

    def _add_joint_limits(self, pose: Pose, weight_scale: float) -> int:
        """Soft limits: rows ``theta - theta_max`` on parts rotated beyond their limit."""
        from .rotations import log_so3

        n = 0
        R = pose.R_local
        tr = R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2]
        ang = np.arccos(np.clip((tr - 1.0) * 0.5, -1.0, 1.0))
        for j, lim, cols, codes in self._limits:
            if ang[j] <= lim:
                continue
            w = log_so3(pose.R_local[j])
            th = float(np.linalg.norm(w))
            if th <= lim:
                continue
            axis = w / th                    # d theta / d delta (right increment) = axis^T
            A = axis[codes][None, :]
            self.ne.add_rows(cols, A, np.array([lim - th]), JOINT_LIMIT_WEIGHT * weight_scale)
            n += 1
        return n

    # ---- the frame solve -------------------------------------------------------------
    def _robust_c(self, n_views_pts):
        """Robust thresholds from the last residuals: a number, or (P,) per part (``per_part_scale``)."""
        if self.kind == eq.ROBUST_NONE:
            return 1.0
        if not self.options.per_part_scale:
            parts = [self.resid[vi][lev][:n:SCALE_SUBSAMPLE] for vi, lev, n in n_views_pts]
            med = float(eq.abs_median(np.concatenate(parts))) if parts else float("nan")
            sigma = MAD_TO_SIGMA * med if np.isfinite(med) else MIN_SIGMA
            return self.robust_k * max(sigma, MIN_SIGMA)
        P = len(self.body.parts)
        if not n_views_pts:
            return np.full(P, self.robust_k * MIN_SIGMA)
        a = np.concatenate([self.resid[vi][lev][:n:SCALE_SUBSAMPLE] for vi, lev, n in n_views_pts])
        p = np.concatenate([self._level_parts[vi][lev][::SCALE_SUBSAMPLE] for vi, lev, n in n_views_pts])
        return part_robust_scales(a, p, P, self.robust_k, MAD_TO_SIGMA, MIN_SIGMA)

    def _pass(self, pts_level, lev: int, T: np.ndarray, robust_c: float, do_matrix: bool, vis=None) -> None:
        for vi, pts in enumerate(pts_level):
            if vi in self.skip:
                continue
            eq.accumulate(self.ne, pts, T, self.T_cam_world[vi], self.next_images[vi].cameras[lev].K,
                          self.next_images[vi].stacks[lev], self.kind, robust_c, self.resid[vi][lev],
                          do_matrix, self.options.photometric,
                          None if vis is None else vis[vi][0], 2**lev)

    def extract(self, T_ref: np.ndarray, renders) -> list[list[eq.PointSet]]:
        """Model points per view and level from the renders at the reference pose."""
        out = []
        for vi, (labels, depth) in enumerate(renders):
            cam = self.cameras[vi]
            per = []
            for lev in range(self.levels):
                pts = eq.extract_points(labels, depth, cam.K, self.T_world_cam[vi], T_ref, self.cols.active,
                                        self.ref_images[vi].stacks[lev][:, :, 0], 2**lev,
                                        self.options.boundary_weight, self.bufs[vi][lev])
                if self.options.max_points and pts.n > self.options.max_points:
                    pts = pts.take(self.options.max_points, self.rng)
                per.append(pts)
            out.append(per)
        self._level_parts = [[p.part for p in per] for per in out]
        return out

    def solve_frame(self, pose_ref: Pose, renders, delta_pred: np.ndarray | None = None,
                    iterations: int | None = None) -> tuple[Pose, FrameResult]:
        """Estimate the pose at the 'next' frame from the reference frame's pose and renders.

        Args:
            pose_ref: pose at the reference frame (the renders' pose).
            renders: per view (labels, depth) at ``pose_ref``.
            delta_pred: (n,) predicted increment to start from (None: zero).
            iterations: override of ``options.iterations``.

        Returns:
            (pose at the next frame, :class:`FrameResult`).
        """
        opt = self.options
        iters = opt.iterations if iterations is None else iterations
        t0 = time.perf_counter()
        T_ref = self.math.fk(pose_ref)
        pts = self.extract(T_ref, renders)
        anchors = self.anchors
        if anchors is not None:
            anchors.begin(T_ref, renders, self.skip, self.ref_images)
            anchors.gate_flow(pts)
        t_build = time.perf_counter() - t0
        t_solve = 0.0
        ne = self.ne
        is_trans = self.cols.is_trans
        # residual with no motion (the frame difference on the model) at level 0
        t1 = time.perf_counter()
        ne.reset()
        self._pass([p[0] for p in pts], 0, T_ref, 1.0, False)
        rms_start = ne.rms
        pose = pose_ref if delta_pred is None else self.math.apply(pose_ref, delta_pred)
        flags: set[str] = set(self.view_flags)
        seen = np.zeros(len(self.body.parts), np.int64)  # model points per part in the used views
        for vi, p in enumerate(pts):
            if vi not in self.skip:
                seen += np.diff(p[0].part_start)
        flags.update(f"unseen:{part.name}" for j, part in enumerate(self.body.parts) if part.dof and not seen[j])
        n_it = 0
        cond = float("nan")
        failed = False
        H_last = None
        prev_sizes = None
        for lev in reversed(range(self.levels)):
            level_pts = [p[lev] for p in pts]
            sizes = [(vi, lev, p.n) for vi, p in enumerate(level_pts) if vi not in self.skip]
            T = self.math.fk(pose)
            if self.kind == eq.ROBUST_NONE:
                robust_c = 1.0
            elif prev_sizes is None:
                # coarsest level: a residual pass for the robust scale
                ne.reset()
                self._pass(level_pts, lev, T, 1.0, False)
                robust_c = self._robust_c(sizes)
            else:
                # finer levels: the scale of the coarser level's last residuals (no extra pass)
                robust_c = self._robust_c(prev_sizes)
            prev_sizes = sizes
            vis = None
            if opt.visibility and lev <= opt.visibility_levels - 1:
                # occlusion at the current estimate: one region render (the points stay the frame's)
                vis = self.renderer.render_all(T)
            n_level = iters + (opt.coarse_extra_iterations if lev > 0 else 0)
            for it in range(n_level):
                ne.reset()
                self._pass(level_pts, lev, T, robust_c, True, vis)
                if anchors is not None:
                    anchors.add(ne, lev, T, self.next_images)
                if ne.n_equations < MIN_EQUATIONS:
                    break
                ts = time.perf_counter()
                H, g = ne.finish(T, self.cols)
                rot_scale = float(np.mean(np.diag(H)[~is_trans])) if np.any(~is_trans) else 1.0
                if opt.joint_limits and self._limits and self._add_joint_limits(pose, rot_scale):
                    flags.add("joint_limit")
                if lev == 0:
                    H_last = H.copy()
                sol = solve_increment(H, g, is_trans, opt.solver)
                n_it += 1
                if not sol.ok:
                    flags.update(sol.flags)
                    failed = True
                    t_solve += time.perf_counter() - ts
                    break
                d = sol.delta
                rot = np.abs(d[~is_trans]).max(initial=0.0)
                tra = np.abs(d[is_trans]).max(initial=0.0)
                s = min(1.0, MAX_STEP_ROT / max(rot, 1e-12), MAX_STEP_TRANS / max(tra, 1e-12))
                if s < 1.0:
                    d = d * s
                    flags.add("step_clamped")
                pose = self.math.apply(pose, d)
                T = self.math.fk(pose)
                t_solve += time.perf_counter() - ts
                if self.kind != eq.ROBUST_NONE and it < n_level - 1:
                    robust_c = self._robust_c(sizes)
                if max(rot, tra) * s < CONVERGED_STEP:
                    break
            if failed:
                break
        if H_last is not None:
            ts = time.perf_counter()
            _, cond, cflags = check_system(H_last, is_trans, opt.solver)
            flags.update(f for f in cflags if f == "ill_conditioned")
            t_solve += time.perf_counter() - ts
        pose = PoseMath.orthonormalize(pose)
        ne.reset()
        T = self.math.fk(pose)
        self._pass([p[0] for p in pts], 0, T, 1.0, False)
        rms = ne.rms
        n_eq = ne.n_equations
        terms = anchors.final_stats(T, self.next_images) if anchors is not None else {}
        t_build += time.perf_counter() - t1 - t_solve
        status = STATUS_OK
        if n_eq < MIN_EQUATIONS:
            status = STATUS_LOST
            flags.add("few_equations")
        elif failed or not np.isfinite(rms):
            status = STATUS_DIVERGED
        elif rms > DIVERGE_RATIO * max(rms_start, MIN_SIGMA):
            status = STATUS_DIVERGED
            flags.add("residual_grew")
        elif "ill_conditioned" in flags:
            status = STATUS_DIVERGED
        timings = {"build": 1e3 * t_build, "solve": 1e3 * t_solve}
        if anchors is not None:
            for k, v in anchors.take_times().items():  # included in t_build: split out
                timings[k] = v
                timings["build"] -= v
        res = FrameResult(status, rms, rms_start, n_eq, n_it, cond, sorted(flags), timings, terms)
        return pose, res


# ---------------------------------------------------------------------------
# the loop's policy (the loop itself: mvtrack.trackrun)


def starts_loss(status: str, flags) -> bool:
    """Does a frame with this status and these flags make the following frames lost?

    Every frame not ok does, except one that is only ill-conditioned (a weakly observed
    direction was damped and kept its pose; nothing says the pose is wrong).
    """
    if policy_status(status) == STATUS_OK:
        return False
    flags = set(flags)
    return not (status == STATUS_DIVERGED and "ill_conditioned" in flags
                and not flags & {"residual_grew", "pose_jump", "nonfinite", "singular"})


def next_loss_state(lost: bool, status: str, flags) -> bool:
    """Are the frames after this one lost (until a recovery), given that the frames before it were
    (``lost``)? A frame that starts a loss (:func:`starts_loss`) makes them so, and a loss goes on
    through every frame that is not ok: an ill-conditioned frame starts none, but ends none either
    (only an ok frame, i.e. a recovery, does)."""
    return starts_loss(status, flags) or (lost and policy_status(status) != STATUS_OK)


def motion_prediction(body: Body, prev_pose: Pose | None, pose: Pose, options) -> np.ndarray | None:
    """The increment the next frame's solve starts from: the damped motion of the last frame.

    Args:
        prev_pose, pose: the poses of the two frames before it (as written; ``prev_pose`` None: none).
        options: :class:`TrackOptions` (``predict``, ``predict_damping``).

    Returns:
        (n,) ``predict_damping`` times the increment from ``prev_pose`` to ``pose``, or None (start
        from ``pose``: prediction off, or no frame before).
    """
    if not options.predict or prev_pose is None:
        return None
    return options.predict_damping * increment_between(body, prev_pose, pose)


def better_solve(res_a, pose_a: Pose, res_b, pose_b: Pose, pose_ref: Pose, fps: float) -> bool:
    """Is solve ``a`` of a frame (from ``pose_ref``) better than solve ``b`` of the same frame pair?

    An ok solve beats one that is not; then one without a :func:`pose_jump` from ``pose_ref`` beats a
    jump; then the lower final residual wins (both are measured on the same frame pair's equations,
    rendered at ``pose_ref``); a tie keeps ``b``.
    """
    def rank(res, pose):
        return (res.status != STATUS_OK, pose_jump(pose_ref, pose, fps), res.residual)

    return rank(res_a, pose_a) < rank(res_b, pose_b)


def pose_jump(pose_a: Pose, pose_b: Pose, fps: float) -> bool:
    """True when going from ``pose_a`` to ``pose_b`` in one frame is faster than a body moves.

    See :data:`MAX_ROOT_SPEED` and :data:`MAX_ROTATION_SPEED`.
    """
    dt = 1.0 / float(fps)
    if float(np.linalg.norm(pose_b.t_root - pose_a.t_root)) > MAX_ROOT_SPEED * dt:
        return True
    tr = np.einsum("pji,pji->p", pose_a.R_local, pose_b.R_local)  # trace(R_a^T R_b)
    ang = np.arccos(np.clip((tr - 1.0) * 0.5, -1.0, 1.0))
    return bool(ang.max() > MAX_ROTATION_SPEED * dt)
