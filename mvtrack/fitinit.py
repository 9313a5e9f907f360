"""Automatic fitting of the body model to the silhouettes of all views (fit-init).

The paper fits its model to the first frame by hand (section 2.4, Fig. 10);
this module makes a rough guess exact. The cost is a two-sided, smooth
silhouette distance evaluated with the region renderer:

- *outline* term: every pixel on the outline of the rendered model (a model
  pixel next to background) is back-projected with the rendered depth onto its
  part; the residual is the foreground's signed distance field at its
  projection, ``sdf(u) + 1/2`` (an outline pixel centre lies half a pixel inside
  the silhouette boundary), so the model outline is pulled onto the foreground
  boundary;
- *coverage* term: every foreground pixel the model does not cover gives a
  residual equal to its distance to the nearest model pixel, whose 3D point is
  moved towards it;
- *colour-class* terms (with the views): the parts are grouped by colour,
  learnt from the views at the current pose, and the outline and coverage
  terms are applied to each group's region against the pixels of its colour.
  This places a limb seen against the trunk, which no silhouette shows. They
  are used only where the colours tell the parts apart (a patterned outfit
  falls back to the silhouettes);
- *edge* term (optional): the model's internal occluding contours (a nearer part
  over a farther one) against the distance transform of the image edges;
- a weak *prior* towards the rest angles of the joints (stiffer for twists),
  which only decides what the images cannot (the twist of a round limb).

All motion parameters of the body (the paper's motion vector, 6 + 3 x 11 for
the default body) are refined by Levenberg-Marquardt on these residuals with
the analytic point Jacobian (eq. 8) chained with the projection Jacobian, and
Cauchy weights. Per (view, part) group weights make the fit robust to one view
where a part is hidden: a group whose typical residual is far above that of
the same part in the other views is down-weighted. The fit runs coarse to fine
on an image pyramid: at the coarsest level the limbs with the trunk (root and
the root's branching children) held at the guess, then everything; at half
size a search over each limb (its segments pointed all around their joints,
random joint angles, left/right swaps), scored by the silhouette XOR, the joint
limits and the photo-consistency of the views, escapes the local minima of the
smooth cost (a limb inside the trunk's silhouette, legs crossed the wrong way),
then everything again; the same at full size. Soft joint limits keep knees and
elbows bending the way they can.

Optionally the body's overall size, the lengths of paired limbs and its girth
(the radii of limbs and trunk) are fitted as well
(:func:`~mvtrack.bodyscale.scale_body`), for a body model that is only an
approximation of the subject.

:func:`fit_pose` is the library entry point: it starts from any pose (a user's
guess, or the tracker's current estimate when it re-fits a key frame, see
:meth:`FitOptions.refine`). Pure array code; the renderer is the only heavy
dependency.

This module holds the options, the result, the fitter (stages, limb search,
Levenberg-Marquardt steps) and the photo-consistency of the limb search. The
rest is in flat sibling modules: :mod:`mvtrack.fitlevels` (the masks and
distance fields of a pyramid level), :mod:`mvtrack.partcolours` (the colour
classes), :mod:`mvtrack.fitresiduals` (residuals, weights and Jacobian rows;
:mod:`mvtrack.fitterms` its numba kernels), :mod:`mvtrack.jointprior` (the joint
prior and limits), :mod:`mvtrack.bodyscale` (body scaling) and
:mod:`mvtrack.fitrender` (the renderers); :mod:`mvtrack.fitoverlay` draws the
overlays and :mod:`mvtrack.fitsearch` finds a start's floor position and heading.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace
from typing import Sequence

import numpy as np

from .body import Body
from .bodyscale import limb_groups, scale_body
from .camera import Camera
from .errors import TrackingError
from .fitlevels import _class_masks, _LevelView, _level_views
from .fitrender import _fk_from, _make_renderer, _SilhouetteRenderer
from .fitresiduals import (_cauchy, _cost, _evaluate, _group_weights, _Kinematics, _points_from_pixels, _shape_rows,
                           _Terms)
from .jointprior import JOINT_PRIOR, _local_rotvecs, _rotvecs, joint_limits, joint_prior, joint_prior_cost
from .kinematics import Pose, apply_increment, forward_kinematics
from .rotations import exp_so3, rot_y, rot_z
from .silhouette import disc, iou

log = logging.getLogger(__name__)

# ---- tuning constants ---------------------------------------------------------
#: Pyramid levels used by default, coarsest first (0 = full resolution, k = 1/2^k).
DEFAULT_LEVELS = (2, 1, 0)
#: Cauchy scale of the silhouette residuals (pixels of the level being fitted), by
#: level: wide at the coarse levels to draw in limbs that are far off, tight at
#: full resolution; levels beyond the table use its coarsest entry.
ROBUST_SCALE_BY_LEVEL = {0: 1.5, 1: 2.0, 2: 3.0}
#: Levenberg-Marquardt damping: initial value, factors on reject / accept, give-up value.
LM_MU_INIT = 1e-2
LM_MU_UP = 8.0
LM_MU_DOWN = 0.3
LM_MU_MAX = 1e6
#: Absolute damping added to the Marquardt diagonal, relative to its largest entry
#: (keeps unobservable dofs, e.g. the twist of a cylinder, where they are).
LM_ABS_DAMPING = 1e-6
#: A stage stops when an accepted step lowers the cost by less than this fraction.
REL_COST_TOL = 2e-3
#: Largest rotation (rad) and translation (m) of any dof in one step.
MAX_ROT_STEP = 0.3
MAX_TRANS_STEP = 0.15
#: Prior weight on log scale factors of the body (per unit of cost, at full resolution).
BODY_PRIOR_WEIGHT = 50.0
#: Prior weight on the difference of the log length factors of a limb's two segments (upper arm and
#: forearm, thigh and shin): a straight limb shows its length, not where its joint is. Measured with
#: the subject's own body as the model (fit-init --fit-body on frame 0 of four harness recordings):
#: without it the factors came out upper arm 1.08-1.22, forearm 0.78-0.91.
BODY_RATIO_PRIOR_WEIGHT = 1000.0
#: fit_body adds a ``body`` stage at this many of the finest levels (measured: 3 untangled the legs of a
#: subject smaller than the model, 17 against 28 mm on frame 0, but was worse on 4 of 6 others).
BODY_LEVELS = 2
#: ... and at a coarser level too when the fit there ends below this mean IoU (0 = never).
BODY_EARLY_IOU = 0.85
#: Where the joint prior pulls: "start" (the pose the fit starts from) or "rest".
PRIOR_CENTRE = "start"
#: Weight of a joint-limit violation (cost per rad^2, at full resolution; / 4 per level).
JOINT_LIMIT_WEIGHT = 2000.0
#: In the limb search a joint-limit excess costs this many XOR pixels per rad^2
#: (at full resolution; / 4 per level).
SEARCH_LIMIT_PX_PER_RAD2 = 4000.0
#: Largest change of a log scale factor of the body in one step.
MAX_BODY_STEP = 0.05
#: Random candidates per joint of a limb (and for the whole limb) and round of the
#: ``search`` stage, and the standard deviation (rad) of their rotation about
#: each axis of the joints they move.
SEARCH_CANDIDATES = 16
SEARCH_SIGMA = 0.5
#: Directions tried for the distal segment of each hinged limb (forearm, shin).
SEARCH_DIRECTIONS = 48
#: ... and candidates drawn anywhere in the joint's range (see ``_candidate_rotation``),
#: with this largest rotation (rad) about each axis of a joint without limits.
SEARCH_GLOBAL_CANDIDATES = 8
SEARCH_GLOBAL_ANGLE = 2.0
#: Weight of the colour-class terms, and the levels that use them (colours are
#: learnt from the pose fitted at the coarser levels).
COLOUR_WEIGHT = 0.5
COLOUR_LEVELS = (1, 0)
#: Photo-consistency score of the limb search (with the views): colour differences
#: are truncated at PHOTO_CAP grey levels; a surface point counts as seen by a
#: second view when its rendered depth there agrees within PHOTO_DEPTH_TOL (m);
#: the mean truncated difference, times the number of pairs at the start of the
#: search, is weighted by PHOTO_WEIGHT against the silhouette XOR (px).
PHOTO_CAP = 60.0
PHOTO_DEPTH_TOL = 0.05
PHOTO_WEIGHT = 0.5
#: The limb search skips the photo term of a candidate that could not win even if
#: its photo term were this fraction below the best one's.
PHOTO_MAX_GAIN = 0.25
#: At full resolution the photo term samples every PHOTO_STRIDE_FULL-th pixel.
PHOTO_STRIDE_FULL = 2
#: Rounds of a limb search at full resolution (renders cost 4x those at half size).
FULL_SEARCH_ROUNDS = 1
#: Iterations per stage, by name.
DEFAULT_ITERATIONS = {"torso": 10, "limbs": 10, "all": 12, "body": 12, "search": 2}
#: Stages run at each level by default (coarsest level first). The trunk is held
#: at the guess while the limbs find their silhouettes, then everything moves:
#: measured on simulated first frames from a standing guess, a trunk-first stage
#: let the still misplaced limbs drag the trunk off (a bent knee tilted the
#: abdomen by 20 degrees) and doubled the median joint error. The limb search
#: runs again at full size (one round), where a forearm against the trunk is
#: wide enough to tell (on the shipped pitch sample: 63 -> 10 mm).
DEFAULT_SCHEDULE = (("limbs", "all"), ("search", "all"), ("search", "all"))
#: Fits of a first frame (the fit-init command), each with its own seed of the limb search; the best
#: mean silhouette IoU wins. The search lands in different places: measured on the first frames of
#: 19 simulated recordings (the harness's fast motions and walk, MJPG and mp4v ones, rigs of 2-8
#: cameras, small and large bodies), each from its guess.yaml, mean joint error summed over them
#: 292.4 mm with one seed, 261.4 with the best of 3 by IoU, 261.7 with the best of 5 (the shipped
#: pitch sample with its true cameras: 9.7, 25.6, 9.8, 18.5, 18.6 mm for seeds 0-4, and the highest
#: IoU was the lowest error).
FIT_INIT_RESTARTS = 3


@dataclass(frozen=True)
class FitOptions:
    """What :func:`fit_pose` does.

    Attributes:
        levels: pyramid levels, coarsest first (0 = full size, 1 = half, ...).
        schedule: stages per level (same length as ``levels``); a stage is
            ``torso`` (root and trunk), ``limbs`` (everything else, trunk held),
            ``all``, ``body`` (all pose dofs plus the body's scale factors), or
            ``search`` (random search over each limb's joints scored by the
            silhouette XOR; its "iterations" are rounds over the limbs).
        iterations: maximum accepted LM steps per stage name.
        outline_weight, coverage_weight, edge_weight: weights of the terms
            (edge 0 = off; it needs the views).
        robust_scale_px: Cauchy scale of silhouette residuals (level pixels); a
            number, one per level, or None for :data:`ROBUST_SCALE_BY_LEVEL`.
        group_weights: down-weight (view, part) groups that disagree with the
            other views (robust to a part hidden in one view).
        fit_body: also fit the overall size, paired limb lengths and girth
            (adds a ``body`` stage at the :data:`BODY_LEVELS` finest levels
            unless the schedule has one).
        torso: part names of the trunk (None: the root and its children that
            have more than one child).
        seed: seed of the random limb search (stage ``search``).
        joint_prior: weight of the prior towards the rest angles (0 = off, which
            also turns the limits off), see :data:`JOINT_PRIOR`.
        joint_limit_weight: weight of the soft joint limits
            (:data:`JOINT_LIMITS_DEG`; 0 = off).
        prior_centre: the joint prior pulls towards the ``start`` pose (the
            guess, or the tracker's estimate; a limb search moves it to its
            result) or the ``rest`` pose.
        photo_weight: weight of the photo-consistency of the views in the limb
            search (0 = off; needs the views), see :func:`photo_inconsistency`.
        colour_weight: weight of the colour-class terms (0 = off; they need
            the views): parts are grouped by colour, learnt from the views at
            the current pose, and each group's model region is fitted to the
            pixels of its colour like a silhouette, which places limbs seen
            against the trunk.
        colour_levels: pyramid levels at which the colour terms are used.
        restarts: fits with as many seeds of the limb search (``seed``, ``seed + 1``, ...), of
            which the one whose silhouettes match best (mean IoU) is kept; 1 without a search
            stage (the fit is deterministic then). The fit-init command uses
            :data:`FIT_INIT_RESTARTS`.
    """

    levels: tuple[int, ...] = DEFAULT_LEVELS
    schedule: tuple[tuple[str, ...], ...] = DEFAULT_SCHEDULE
    iterations: dict = field(default_factory=lambda: dict(DEFAULT_ITERATIONS))
    outline_weight: float = 1.0
    coverage_weight: float = 1.0
    edge_weight: float = 0.0
    robust_scale_px: float | tuple[float, ...] | None = None
    group_weights: bool = True
    fit_body: bool = False
    torso: tuple[str, ...] | None = None
    seed: int = 0
    joint_prior: float = JOINT_PRIOR
    joint_limit_weight: float = JOINT_LIMIT_WEIGHT
    prior_centre: str = PRIOR_CENTRE
    photo_weight: float = PHOTO_WEIGHT
    colour_weight: float = COLOUR_WEIGHT
    colour_levels: tuple[int, ...] = COLOUR_LEVELS
    restarts: int = 1

    def replace(self, **kw) -> "FitOptions":
        return replace(self, **kw)

    @staticmethod
    def refine(**kw) -> "FitOptions":
        """Options for refining a pose that is already close (the tracker's key frames):
        half and full resolution, all dofs at once, no limb search."""
        base = FitOptions(levels=(1, 0), schedule=(("all",), ("all",)))
        return base.replace(**kw) if kw else base


@dataclass
class StageLog:
    level: int
    stage: str
    iterations: int
    evaluations: int
    cost_start: float
    cost_end: float


@dataclass
class FitResult:
    """Outcome of :func:`fit_pose`.

    Attributes:
        pose: the fitted pose (of ``body``).
        T_world_part: (P, 4, 4) its part transforms.
        body: the body the pose belongs to (the fitted one with ``fit_body``).
        iou_before, iou_after: (C,) silhouette IoU per view at full resolution.
        labels_before, labels_after: per view (H, W) uint8 region images.
        body_factors: fitted scale factors (``scale`` and one per limb group),
            empty without ``fit_body``.
        stages: per-stage log; ``evaluations`` counts renders of all views.
        seconds: wall time of the fit.
    """

    pose: Pose
    T_world_part: np.ndarray
    body: Body
    iou_before: np.ndarray
    iou_after: np.ndarray
    labels_before: list
    labels_after: list
    body_factors: dict
    stages: list
    seconds: float

    @property
    def evaluations(self) -> int:
        return int(sum(s.evaluations for s in self.stages))


# ---------------------------------------------------------------------------
# the fit


def photo_inconsistency(cameras: Sequence[Camera], images: Sequence[np.ndarray],
                        renders: Sequence[tuple[np.ndarray, np.ndarray]], stride: int = 1,
                        depth_tol: float = PHOTO_DEPTH_TOL) -> tuple[float, int]:
    """How differently the views see the model's surface: (mean truncated difference, pairs).

    Every ``stride``-th model pixel of each view is back-projected with its
    rendered depth and looked up in every other view that sees the same part
    there (rendered depth within ``depth_tol``); the colour difference (BGR
    norm, truncated at :data:`PHOTO_CAP`, divided by it) is averaged over all
    such pairs. A limb placed wrongly inside the silhouettes sees the trunk in
    one view and a leg in another; the right pose sees its own texture twice.

    Args:
        cameras: pinhole cameras of the images; images: (h, w, 3) float32 views;
        renders: per view (labels, depth) of the pose.
    """
    src_view, pts, cols, parts = [], [], [], []
    for a, (cam_a, (lab_a, dep_a)) in enumerate(zip(cameras, renders)):
        v, u = np.nonzero(lab_a[::stride, ::stride])
        if len(u) == 0:
            continue
        v, u = v * stride, u * stride
        _, p_world = _points_from_pixels(cam_a, u.astype(float), v.astype(float), dep_a[v, u].astype(float))
        src_view.append(np.full(len(u), a))
        pts.append(p_world)
        cols.append(images[a][v, u])
        parts.append(lab_a[v, u])
    if not pts:
        return 1.0, 0
    src_view, pts, cols, parts = (np.concatenate(x) for x in (src_view, pts, cols, parts))
    tot = 0.0
    n = 0
    for b, (cam_b, (lab_b, dep_b)) in enumerate(zip(cameras, renders)):
        sel = np.flatnonzero(src_view != b)
        p_cam = cam_b.world_to_cam(pts[sel])
        z = p_cam[:, 2]
        front = z > 1e-6
        sel, p_cam, z = sel[front], p_cam[front], z[front]
        K = cam_b.K
        x, y = p_cam[:, 0] / z, p_cam[:, 1] / z
        ub = np.round(K[0, 0] * x + K[0, 1] * y + K[0, 2]).astype(np.int64)
        vb = np.round(K[1, 1] * y + K[1, 2]).astype(np.int64)
        h, w = lab_b.shape
        inside = (ub >= 0) & (ub < w) & (vb >= 0) & (vb < h)
        sel, ub, vb, z = sel[inside], ub[inside], vb[inside], z[inside]
        seen = (lab_b[vb, ub] == parts[sel]) & (np.abs(dep_b[vb, ub] - z) < depth_tol)
        sel, ub, vb = sel[seen], ub[seen], vb[seen]
        if len(sel) == 0:
            continue
        d = np.linalg.norm(images[b][vb, ub] - cols[sel], axis=1)
        tot += float(np.sum(np.minimum(d, PHOTO_CAP))) / PHOTO_CAP
        n += len(sel)
    return (tot / n if n else 1.0), n


def _sphere_directions(n: int) -> np.ndarray:
    """(n, 3) unit vectors spread evenly over the sphere (Fibonacci lattice)."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    r = np.sqrt(1.0 - z * z)
    a = np.pi * (3.0 - np.sqrt(5.0)) * k
    return np.stack([r * np.cos(a), r * np.sin(a), z], 1)


def default_torso(body: Body) -> tuple[str, ...]:
    """The root and those of its children that branch (abdomen, chest, waist by default)."""
    par = body.parent_index
    root = int(np.flatnonzero(par < 0)[0])
    kids = [j for j in range(len(body.parts)) if par[j] == root]
    branching = [j for j in kids if np.count_nonzero(par == j) > 1]
    return tuple(body.names[j] for j in [root] + branching)


def _check_inputs(cameras: Sequence[Camera], masks: Sequence[np.ndarray], views) -> None:
    if len(masks) != len(cameras):
        raise ValueError(f"{len(masks)} masks for {len(cameras)} cameras")
    if views is not None and len(views) != len(cameras):
        raise ValueError(f"{len(views)} views for {len(cameras)} cameras")
    for c, m in zip(cameras, masks):
        if np.shape(m) != (c.height, c.width):
            raise ValueError(f"camera {c.name}: mask {np.shape(m)} does not match {c.width}x{c.height}")
        if c.has_distortion:
            raise ValueError(f"camera {c.name} has distortion: undistort the views and pass pinhole cameras")
    if not any(np.any(m) for m in masks):
        raise TrackingError("no foreground in any view: nothing to fit")


def _subset(t: _Terms, sel: np.ndarray) -> _Terms:
    if sel.all():
        return t
    return _Terms(t.r[sel], t.w[sel], t.group[sel], t.part[sel], t.p_world[sel], t.g_world[sel],
                  t.scale[sel], t.masks, t.labels)


class _Fitter:
    """State of one fit: pose, body (and its scale factors), options."""

    def __init__(self, cameras, body, masks, views, pose, options):
        self.cameras = list(cameras)
        self.masks = [np.asarray(m, bool) for m in masks]
        self.views = views
        self.options = options
        self.body0 = body
        self.body = body
        self.pose = pose.copy()
        self.kin = _Kinematics(body)
        self.P = len(body.parts)
        named = limb_groups(body)
        self.group_names = list(named)
        self.groups = [named[k] for k in self.group_names]
        self.log_factors = np.zeros(2 + len(self.groups))   # log scale, log lengths, log girth (cumulative)
        # (pairs, factors): e_a - e_b for each limb group b whose parts are children of group a's
        pairs = [(1 + a, 1 + c) for a, ga in enumerate(self.groups) for c, gc in enumerate(self.groups)
                 if all(body.parent_index[j] in ga for j in gc)]
        self.ratio_D = np.zeros((len(pairs), len(self.log_factors)))
        for k, (a, c) in enumerate(pairs):
            self.ratio_D[k, a], self.ratio_D[k, c] = 1.0, -1.0
        torso_names = options.torso if options.torso is not None else default_torso(body)
        for n in torso_names:
            if n not in body.index:
                raise ValueError(f"torso part {n!r} not in the body")
        self.torso = np.zeros(self.P, bool)
        self.torso[[body.index[n] for n in torso_names]] = True
        self.cull_back = _make_renderer(body, self.cameras[:1]).cull_back
        self.stages: list[StageLog] = []
        self.rng = np.random.default_rng(options.seed)
        self.limits = joint_limits(body)
        if options.prior_centre not in ("start", "rest"):
            raise ValueError(f"prior_centre: expected start or rest, got {options.prior_centre!r}")
        self.prior_ref = pose.R_local.copy() if options.prior_centre == "start" else None
        lay = body.layout
        self.col_part = np.array([j for j, _ in lay.columns], np.int64)
        self.is_rot = np.array([d.startswith("r") for _, d in lay.columns])

    def factors(self, log_factors: np.ndarray | None = None) -> dict[str, float]:
        """{"scale", <limb group>..., "girth"} of ``log_factors`` (default: the current ones)."""
        f = np.exp(self.log_factors if log_factors is None else log_factors)
        return {"scale": float(f[0]), **{k: float(v) for k, v in zip(self.group_names, f[1:-1])},
                "girth": float(f[-1])}

    def body_for(self, log_factors: np.ndarray) -> Body:
        f = self.factors(log_factors)
        return scale_body(self.body0, f["scale"], {k: f[k] for k in self.group_names}, girth=f["girth"])

    def _columns(self, stage: str) -> np.ndarray:
        if stage == "torso":
            return self.torso[self.col_part]
        if stage == "limbs":
            return ~self.torso[self.col_part]
        if stage in ("all", "body"):
            return np.ones(self.kin.n, bool)
        raise ValueError(f"unknown stage {stage!r}")

    def limb_chains(self) -> list[list[int]]:
        """Each limb as the chain from its first part outside the trunk to its leaf."""
        par = self.body.parent_index
        P = self.P
        leaves = [j for j in range(P) if not np.any(par == j) and not self.torso[j]]
        chains = []
        for leaf in leaves:
            chain = [a for a in self.body.ancestors[leaf] if not self.torso[a]]
            if chain:
                chains.append(chain)
        return chains

    def _candidate_rotation(self, j: int, R: np.ndarray, rng: np.random.Generator, anywhere: bool) -> np.ndarray:
        """A random local rotation of part j: near ``R``, or (``anywhere``) drawn over its range.

        The range is the joint-limit box where the part has one (a knee or an
        elbow anywhere in its bend), else rotation vectors up to
        :data:`SEARCH_GLOBAL_ANGLE` from rest; the part's own dofs only.
        """
        from .body import DOF_NAMES

        dofs = [DOF_NAMES.index(d) - 3 for d in self.body.parts[j].dof]
        if not dofs:
            return R
        if not anywhere:
            return R @ exp_so3(self._part_axes(j) @ rng.normal(0.0, SEARCH_SIGMA, len(dofs)))
        w = _rotvecs(R[None])[0]
        lo, hi = self.limits[j, :, 0], self.limits[j, :, 1]
        lo = np.where(np.isfinite(lo), lo, -SEARCH_GLOBAL_ANGLE)
        hi = np.where(np.isfinite(hi), hi, SEARCH_GLOBAL_ANGLE)
        w[dofs] = rng.uniform(lo[dofs], hi[dofs])
        return exp_so3(w)

    def hinged_pairs(self) -> list[tuple[int, int, float]]:
        """(proximal, distal, flexion sign) of limbs whose distal joint is a hinge about its y axis.

        A hinge: the distal part's limits allow a wide ry range of one sign
        (elbow: forwards, negative; knee: backwards, positive) and little rx.
        """
        out = []
        par = self.body.parent_index
        for chain in self.limb_chains():
            for d in chain:
                p = int(par[d])
                if p < 0 or self.torso[p]:
                    continue
                lo, hi = self.limits[d, :, 0], self.limits[d, :, 1]
                if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
                    continue
                if hi[1] - lo[1] > np.radians(90) and hi[0] - lo[0] < np.radians(60):
                    out.append((p, d, 1.0 if hi[1] > -lo[1] else -1.0))
        return out

    def _point_segment(self, pose: Pose, j: int, u: np.ndarray) -> Pose:
        """The pose with part j's long axis (its -z, the bone) turned onto world ``u``
        by the shortest rotation (children follow)."""
        T = forward_kinematics(self.body, pose)
        d = -T[j, :3, 2]
        axis = np.cross(d, u)
        sn, cs = float(np.linalg.norm(axis)), float(np.dot(d, u))
        if sn < 1e-9:
            if cs > 0:
                return pose
            axis = T[j, :3, 0]
            sn = 1.0
        w_world = axis / sn * np.arctan2(sn, cs)
        cand = pose.copy()
        # a world rotation of part j: R_world_j' = exp(w) R_world_j, i.e. R_local' = R_local exp(R_world_j^T w)
        cand.R_local[j] = pose.R_local[j] @ exp_so3(T[j, :3, :3].T @ w_world)
        return cand

    def _point_hinge(self, pose: Pose, prox: int, dist: int, sign: float, u: np.ndarray) -> Pose | None:
        """The pose with the distal segment of a hinged limb pointing along world ``u``.

        The proximal part turns about its own long (z) axis so that ``u`` lies in
        its flexion plane, and the hinge bends to reach ``u``; the proximal
        direction is kept. None when the hinge's limits cannot reach ``u``.
        """
        T = forward_kinematics(self.body, pose)
        q = T[prox, :3, :3].T @ u                       # target in the proximal frame
        rxy = float(np.hypot(q[0], q[1]))
        alpha = float(np.arctan2(q[1], q[0]))
        # distal bone direction Ry(phi) (0, 0, -1) = (-sin phi, 0, -cos phi); its x must
        # point to the flexion side: x = -sign * rxy after turning by tau
        tau = alpha if sign < 0 else alpha + np.pi
        phi = float(np.arctan2(sign * rxy, -q[2]))
        lo, hi = self.limits[dist, 1]
        if not lo <= phi <= hi:
            return None
        cand = pose.copy()
        cand.R_local[prox] = pose.R_local[prox] @ rot_z(tau)
        cand.R_local[dist] = rot_y(phi)
        return cand

    def mirrored_chains(self) -> list[tuple[list[int], list[int]]]:
        """Pairs of limb chains whose part names differ only by ``_l`` / ``_r``."""
        chains = {tuple(self.body.names[j] for j in c): c for c in self.limb_chains()}
        out = []
        for names, c in chains.items():
            if all(n.endswith("_l") for n in names):
                twin = tuple(n[:-2] + "_r" for n in names)
                if twin in chains:
                    out.append((c, chains[twin]))
        return out

    def search_limbs(self, level: int, lviews: list[_LevelView], rounds: int, rng: np.random.Generator) -> None:
        """Random search over each limb's joint angles, scored by silhouette XOR.

        Escapes the local minima of the smooth cost where a limb lies inside the
        trunk's silhouette or on the wrong side of another limb.
        """
        lcams = [lv.camera for lv in lviews]
        renderer = _make_renderer(self.body, lcams, self.cull_back)

        opt = self.options
        limit_w = SEARCH_LIMIT_PX_PER_RAD2 / 4.0**level if opt.joint_limit_weight > 0 and opt.joint_prior > 0 \
            else 0.0

        use_photo = opt.photo_weight > 0 and all(lv.image is not None for lv in lviews)
        photo_pairs = [0]

        best_photo = [np.inf]

        # without the photo term only the silhouettes count: the moved limb alone is re-rasterised
        sil = _SilhouetteRenderer(renderer, self.body) if not use_photo and renderer.backend == "numba" else None
        base = [None, None, None]   # self.pose as last seen (object, a copy of it) and its T

        def base_T():
            p = self.pose
            if base[0] is not p or not (np.array_equal(base[1].R_local, p.R_local)
                                        and np.array_equal(base[1].t_root, p.t_root)):
                base[0], base[1], base[2] = p, p.copy(), forward_kinematics(self.body, p)
            return base[2]

        def score(pose, bound=np.inf):
            """Silhouette XOR (px), plus the joint-limit excess and the photo-inconsistency in px.

            The photo term is only computed when the rest leaves the candidate a
            chance to beat ``bound`` (it can gain at most PHOTO_MAX_GAIN of the
            best photo term so far); otherwise the lower bound is returned.
            """
            if sil is not None:   # candidates vary self.pose (the best so far)
                T_base = base_T()
                T = _fk_from(self.body, pose, base[1], T_base)
                masks = sil.masks(T, T_base)
                total = float(sum(np.count_nonzero(m ^ lv.fg) for m, lv in zip(masks, lviews)))
            else:
                T = forward_kinematics(self.body, pose)
                renders = [renderer.render(T, i) for i in range(len(lviews))]
                total = float(sum(np.count_nonzero((lab > 0) ^ lv.fg) for (lab, _), lv in zip(renders, lviews)))
            if limit_w > 0.0:
                w = _local_rotvecs(self.body, pose)
                viol = np.maximum(w - self.limits[..., 1], 0.0) + np.minimum(w - self.limits[..., 0], 0.0)
                total += limit_w * float(np.sum(viol ** 2))
            if use_photo:
                if photo_pairs[0] and total + (1.0 - PHOTO_MAX_GAIN) * best_photo[0] >= bound:
                    return total + (1.0 - PHOTO_MAX_GAIN) * best_photo[0]
                mean, pairs = photo_inconsistency(lcams, [lv.image for lv in lviews], renders,
                                                  stride=PHOTO_STRIDE_FULL if level == 0 else 1)
                if photo_pairs[0] == 0:
                    photo_pairs[0] = max(pairs, 1)        # the scale: pairs at the start pose
                photo = opt.photo_weight * photo_pairs[0] * mean
                if total + photo < bound:
                    best_photo[0] = photo
                total += photo
            return total

        best = score(self.pose)
        start = best
        n_eval = 1
        for _ in range(rounds):
            # left/right swaps of mirrored limbs (side views cannot tell the legs apart)
            S = np.diag([1.0, -1.0, 1.0])
            for left, right in self.mirrored_chains():
                cand = self.pose.copy()
                for a, b in zip(left, right):
                    cand.R_local[a] = S @ self.pose.R_local[b] @ S
                    cand.R_local[b] = S @ self.pose.R_local[a] @ S
                s = score(cand, best)
                n_eval += 1
                if s < best:
                    best, self.pose = s, cand
            # hinged limbs: the proximal, then the distal segment pointed in directions
            # all around its joint
            for prox, dist, sign in self.hinged_pairs():
                for u in _sphere_directions(SEARCH_DIRECTIONS):
                    cand = self._point_segment(self.pose, prox, u)
                    s = score(cand, best)
                    n_eval += 1
                    if s < best:
                        best, self.pose = s, cand
                for u in _sphere_directions(SEARCH_DIRECTIONS):
                    cand = self._point_hinge(self.pose, prox, dist, sign, u)
                    if cand is None:
                        continue
                    s = score(cand, best)
                    n_eval += 1
                    if s < best:
                        best, self.pose = s, cand
            for chain in self.limb_chains():
                # candidates: each joint of the chain alone (proximal first), then the whole chain
                for subset in [[j] for j in chain] + ([chain] if len(chain) > 1 else []):
                    for k in range(SEARCH_CANDIDATES + SEARCH_GLOBAL_CANDIDATES):
                        cand = self.pose.copy()
                        for j in subset:
                            cand.R_local[j] = self._candidate_rotation(j, cand.R_local[j], rng,
                                                                       k >= SEARCH_CANDIDATES)
                        s = score(cand, best)
                        n_eval += 1
                        if s < best:
                            best, self.pose = s, cand
        if self.prior_ref is not None:
            self.prior_ref = self.pose.R_local.copy()     # the search's result is the new start
        self.stages.append(StageLog(level, "search", rounds, n_eval, float(start), float(best)))
        log.debug("fit-init: level %d search %d renders score %.0f -> %.0f px", level, n_eval, start, best)

    def _part_axes(self, j: int) -> np.ndarray:
        """(3, k) unit axes of part j's rotation dofs (its dofs must all be rotations)."""
        from .body import DOF_NAMES

        return np.eye(3)[:, [DOF_NAMES.index(d) - 3 for d in self.body.parts[j].dof]]

    def run_stage(self, level: int, lviews: list[_LevelView], stage: str, max_iter: int,
                  scale_px: float) -> None:
        """Levenberg-Marquardt on one stage's dofs; every trial step re-renders all views."""
        opt = self.options
        if stage == "search":
            self.search_limbs(level, lviews, max_iter if level > 0 else min(max_iter, FULL_SEARCH_ROUNDS), self.rng)
            return
        with_body = stage == "body"
        cols = self._columns(stage)
        nc = int(cols.sum())
        if nc == 0 and not with_body:
            return
        use_edges = opt.edge_weight > 0 and self.views is not None
        lcams = [lv.camera for lv in lviews]
        renderer = _make_renderer(self.body, lcams, self.cull_back)
        prior_w = BODY_PRIOR_WEIGHT / 4.0**level
        # the body factors' prior: logf^T Q logf (each factor towards 1, a limb's segments together)
        Q = prior_w * np.eye(len(self.log_factors)) \
            + BODY_RATIO_PRIOR_WEIGHT / 4.0**level * (self.ratio_D.T @ self.ratio_D)
        joint_w = opt.joint_prior / 4.0**level
        limit_w = (opt.joint_limit_weight / opt.joint_prior) if opt.joint_prior > 0 else 0.0
        n_groups = len(lviews) * self.P

        def evaluate(pose, body, rend):
            T = forward_kinematics(body, pose)
            terms = _evaluate(rend, lviews, T, self.P, opt, use_edges, scale_px)
            return T, terms

        def weights(terms):
            if not opt.group_weights:
                return np.ones(n_groups)
            return _group_weights(terms, len(lviews), self.P, scale_px)

        def total_cost(terms, G, logf, pose):
            c = _cost(terms, G)
            if joint_w > 0:
                c += joint_w * joint_prior_cost(self.body, pose, limit_weight=limit_w, limits=self.limits,
                                                reference=self.prior_ref)
            if with_body:
                c += float(logf @ Q @ logf)
            return c

        T, terms = evaluate(self.pose, self.body, renderer)
        if len(terms.r) == 0:
            raise TrackingError("the model projects into no view: the guess is too far off")
        G = weights(terms)
        cost = total_cost(terms, G, self.log_factors, self.pose)
        entry = StageLog(level, stage, 0, 1, cost, cost)
        mu = LM_MU_INIT
        while entry.iterations < max_iter:
            rows = self.kin.rows(T, terms.part, terms.p_world, terms.g_world)[:, cols]
            if with_body:
                rows = np.concatenate([rows, _shape_rows(self.body, T, self.groups, terms.part,
                                                         terms.p_world, terms.g_world)], axis=1)
            _, irls = _cauchy(terms.r, terms.scale)
            W = terms.w * G[terms.group] * irls
            A = (rows * W[:, None]).T @ rows
            b = rows.T @ (W * terms.r)
            if joint_w > 0:
                _, gp, Hp = joint_prior(self.body, self.pose, limit_weight=limit_w, limits=self.limits,
                                        reference=self.prior_ref)
                A[:nc, :nc] += joint_w * Hp[np.ix_(cols, cols)]
                b[:nc] += joint_w * gp[cols]
            if with_body:   # prior logf^T Q logf: gradient 2 Q logf, Hessian 2 Q
                A[nc:, nc:] += 2.0 * Q
                b[nc:] += 2.0 * Q @ self.log_factors
            diag = np.diag(A).copy()
            eps = LM_ABS_DAMPING * max(float(diag.max()), 1e-12)
            accepted = False
            rel = 0.0
            while mu < LM_MU_MAX:
                try:
                    step = -np.linalg.solve(A + np.diag(mu * (diag + eps) + eps), b)
                except np.linalg.LinAlgError:
                    mu *= LM_MU_UP
                    continue
                step = self._clamp(step, cols, nc)
                delta = np.zeros(self.kin.n)
                delta[cols] = step[:nc]
                logf = self.log_factors + step[nc:] if with_body else self.log_factors
                body_t = self.body_for(logf) if with_body else self.body
                rend_t = _make_renderer(body_t, lcams, self.cull_back) if with_body else renderer
                pose_t = apply_increment(self.body, self.pose, delta)
                T_t, terms_t = evaluate(pose_t, body_t, rend_t)
                entry.evaluations += 1
                cost_t = total_cost(terms_t, G, logf, pose_t) if len(terms_t.r) else np.inf
                if cost_t < cost:
                    rel = (cost - cost_t) / max(cost, 1e-12)
                    self.pose, self.body, T, terms, renderer = pose_t, body_t, T_t, terms_t, rend_t
                    self.log_factors = logf
                    G = weights(terms)
                    cost = total_cost(terms, G, self.log_factors, self.pose)
                    mu = max(mu * LM_MU_DOWN, 1e-8)
                    accepted = True
                    entry.iterations += 1
                    break
                mu *= LM_MU_UP
            if not accepted or rel < REL_COST_TOL:
                break
        entry.cost_end = cost
        self.stages.append(entry)
        log.debug("fit-init: level %d %-5s %2d steps %2d renders cost %.4g -> %.4g", level, stage,
                  entry.iterations, entry.evaluations, entry.cost_start, cost)

    def _clamp(self, step: np.ndarray, cols: np.ndarray, nc: int) -> np.ndarray:
        """Scale the step so no dof moves more than MAX_*_STEP."""
        rot = self.is_rot[cols]
        s = 1.0
        if np.any(rot):
            s = min(s, MAX_ROT_STEP / max(float(np.abs(step[:nc][rot]).max()), 1e-12))
        if np.any(~rot):
            s = min(s, MAX_TRANS_STEP / max(float(np.abs(step[:nc][~rot]).max()), 1e-12))
        if len(step) > nc:
            s = min(s, MAX_BODY_STEP / max(float(np.abs(step[nc:]).max()), 1e-12))
        return step * s


def render_labels(body: Body, cameras: Sequence[Camera], pose: Pose) -> list[np.ndarray]:
    """Region images (H, W) uint8 of ``pose`` in every camera."""
    rend = _make_renderer(body, cameras)
    T = forward_kinematics(body, pose)
    return [rend.render(T, i)[0] for i in range(len(cameras))]


#: A view whose temporal-median background holds the subject (a subject that stays in place: the median
#: has it where it stood) says 'background' on the parts that never moved: near the start pose (the model
#: grown by :data:`HELD_NEAR_PX`, px at 240 rows) its foreground covers less than :data:`HELD_MAX_FOREGROUND`
#: of the model's area. Measured on the first frames of 18 harness recordings (7 motions, 4 codecs), from
#: the true pose and from two guesses of it 8 cm, 12 degrees and each joint 10 degrees off (foreground
#: near the model over the model's area, 72 views each): with the clips 0.79-1.28; with the median 0.04-0.75
#: where the subject stays (punch, kick, spin, two views of the pitch), 0.85-1.21 where it moves on
#: (walk, cartwheel, the pitch's other two views). See :func:`fill_held_views`.
HELD_MAX_FOREGROUND = 0.77
HELD_NEAR_PX = 24


def fill_held_views(labels: Sequence[np.ndarray], masks: Sequence[np.ndarray]) -> tuple[list, list]:
    """The masks of a first frame against a temporal median, where the median holds the subject.

    The silhouettes say nothing where the subject never left its place (there the median is the subject);
    what is foreground there still is (the parts that moved on later). So a held view's mask becomes its
    own foreground or the model's silhouette at the start pose: the fit keeps that pose where the images
    cannot tell, and follows the foreground that is seen.

    Args:
        labels: per view (H, W) region images of the start pose (0 off the body).
        masks: per view (H, W) bool foreground masks.

    Returns:
        ``(masks, held)``: the masks (held views filled, the others as given) and per view whether it is
        held (:data:`HELD_MAX_FOREGROUND`).
    """
    import cv2

    out, held = [], []
    for lab, m in zip(labels, masks):
        model = lab > 0
        n = int(np.count_nonzero(model))
        if n == 0:
            out.append(m)
            held.append(False)
            continue
        near = cv2.dilate(model.astype(np.uint8), disc(HELD_NEAR_PX * model.shape[0] / 240))
        h = np.count_nonzero(m & near.astype(bool)) < HELD_MAX_FOREGROUND * n
        held.append(bool(h))
        out.append(m | model if h else m)
    return out, held


def silhouette_iou(labels: Sequence[np.ndarray], masks: Sequence[np.ndarray]) -> np.ndarray:
    """(C,) IoU of each view's model silhouette (labels > 0) with its foreground mask."""
    return np.array([iou(lab > 0, m) for lab, m in zip(labels, masks)])


def fit_pose(cameras: Sequence[Camera], body: Body, masks: Sequence[np.ndarray], init: Pose,
             options: FitOptions = FitOptions(), views: Sequence[np.ndarray] | None = None) -> FitResult:
    """Refine ``init`` so that the model's silhouettes match ``masks`` in every view.

    Args:
        cameras: the rig's cameras, pinhole (views undistorted), full size.
        body: the body model.
        masks: per camera (H, W) bool foreground silhouettes.
        init: the starting pose (a guess, or the tracker's current estimate).
        options: :class:`FitOptions`.
        views: per camera (H, W, 3) BGR uint8 undistorted views (edge term only).

    Returns:
        :class:`FitResult` (pose, IoU per view before and after, ...).

    Raises:
        TrackingError: no foreground at all, or the model leaves every view.
    """
    t0 = time.perf_counter()
    _check_inputs(cameras, masks, views)
    if len(options.schedule) != len(options.levels):
        raise ValueError("options.schedule needs one stage list per level")
    if options.restarts < 1:
        raise ValueError(f"options.restarts must be at least 1, got {options.restarts}")
    searches = any("search" in s for s in options.schedule)
    n = options.restarts if searches else 1
    best = None
    for k in range(n):
        res = _fit_once(cameras, body, masks, init, options.replace(seed=options.seed + k), views)
        if n > 1:
            log.debug("fit-init: restart %d of %d (seed %d): mean IoU %.4f", k + 1, n, options.seed + k,
                      float(np.mean(res.iou_after)))
        if best is None or float(np.mean(res.iou_after)) > float(np.mean(best.iou_after)):
            best = res
    return replace(best, seconds=time.perf_counter() - t0)


def _fit_once(cameras: Sequence[Camera], body: Body, masks: Sequence[np.ndarray], init: Pose,
              options: FitOptions, views: Sequence[np.ndarray] | None) -> FitResult:
    """:func:`fit_pose` with one seed (inputs checked)."""
    t0 = time.perf_counter()
    schedule = [tuple(s) for s in options.schedule]
    if options.fit_body and not any("body" in s for s in schedule):
        for k in range(max(0, len(schedule) - BODY_LEVELS), len(schedule)):
            schedule[k] = schedule[k] + ("body",)
    fitter = _Fitter(cameras, body, masks, views, init, options)
    labels_before = render_labels(body, cameras, init)
    if options.robust_scale_px is None:
        coarsest = ROBUST_SCALE_BY_LEVEL[max(ROBUST_SCALE_BY_LEVEL)]
        scales = [ROBUST_SCALE_BY_LEVEL.get(lev, coarsest) for lev in options.levels]
    else:
        scales = np.broadcast_to(np.asarray(options.robust_scale_px, float), (len(options.levels),))
    for level, stages, scale_px in zip(options.levels, schedule, scales):
        lviews = _level_views(cameras, fitter.masks, level, views, options.edge_weight > 0)
        if views is not None and options.colour_weight > 0 and level in options.colour_levels:
            labels_now = render_labels(fitter.body, cameras, fitter.pose)
            per_view, colours, quality, acc = _class_masks(cameras, views, fitter.masks, labels_now, fitter.P,
                                                           level)
            for lv, cl in zip(lviews, per_view):
                lv.classes = cl
            log.debug("fit-init: level %d colour accuracy %.2f, %d classes used; (recall, precision): %s",
                      level, acc, len(per_view[0]),
                      "; ".join(f"{'+'.join(body.names[j] for j in c)} ({q[0]:.2f}, {q[1]:.2f})"
                                for c, q in quality))
        for stage in stages:
            fitter.run_stage(level, lviews, stage, int(options.iterations.get(stage, DEFAULT_ITERATIONS["all"])),
                             float(scale_px))
        if options.fit_body and "body" not in stages and BODY_EARLY_IOU > 0:
            # a model far from the subject's size: its limbs find the wrong silhouettes before the finer
            # levels' body stages run (a too-large model crosses its legs); adapt the size here already
            labels_now = render_labels(fitter.body, cameras, fitter.pose)
            if float(np.mean(silhouette_iou(labels_now, fitter.masks))) < BODY_EARLY_IOU:
                fitter.run_stage(level, lviews, "body",
                                 int(options.iterations.get("body", DEFAULT_ITERATIONS["body"])), float(scale_px))
    labels_after = render_labels(fitter.body, cameras, fitter.pose)
    factors = fitter.factors() if options.fit_body else {}
    return FitResult(pose=fitter.pose, T_world_part=forward_kinematics(fitter.body, fitter.pose),
                     body=fitter.body, iou_before=silhouette_iou(labels_before, fitter.masks),
                     iou_after=silhouette_iou(labels_after, fitter.masks), labels_before=labels_before,
                     labels_after=labels_after, body_factors=factors, stages=fitter.stages,
                     seconds=time.perf_counter() - t0)
