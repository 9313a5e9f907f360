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
(the radii of limbs and trunk) are fitted as well (:func:`scale_body`), for a
body model that is only an approximation of the subject.

:func:`fit_pose` is the library entry point: it starts from any pose (a user's
guess, or the tracker's current estimate when it re-fits a key frame, see
:meth:`FitOptions.refine`). Pure array code; the renderer is the only heavy
dependency.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace
from typing import Sequence

import cv2
import numpy as np

from .body import Body
from .camera import Camera
from .errors import TrackingError
from .imageops import level_camera
from .kinematics import Pose, apply_increment, forward_kinematics, place_part
from .rotations import exp_so3, rot_y, rot_z
from .silhouette import euclidean_distance, iou, signed_distance

log = logging.getLogger(__name__)

# ---- tuning constants ---------------------------------------------------------
#: Outline and coverage terms by the numba kernels of :mod:`mvtrack.fitterms` (False: the numpy
#: reference, :func:`_silhouette_terms`).
FAST_TERMS = True
#: Pyramid levels used by default, coarsest first (0 = full resolution, k = 1/2^k).
DEFAULT_LEVELS = (2, 1, 0)
#: Cauchy scale of the silhouette residuals (pixels of the level being fitted), by
#: level: wide at the coarse levels to draw in limbs that are far off, tight at
#: full resolution; levels beyond the table use its coarsest entry.
ROBUST_SCALE_BY_LEVEL = {0: 1.5, 1: 2.0, 2: 3.0}
#: Cauchy scale of the edge residuals (level pixels).
EDGE_SCALE_PX = 1.5
#: At most this many outline / coverage pixels per view and evaluation (strided).
MAX_OUTLINE_PER_VIEW = 2500
MAX_COVERAGE_PER_VIEW = 2500
#: A (view, part) group whose median |residual| exceeds this many times the
#: median of the same part over the views is down-weighted (quadratically).
GROUP_OUTLIER_RATIO = 3.0
#: Groups with fewer residuals than this keep weight 1 (too few to judge).
GROUP_MIN_COUNT = 6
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
#: Gaussian smoothing (px) of the signed distance field before its gradient.
SDF_SMOOTH_SIGMA = 0.7
#: Canny thresholds (grey levels) of the optional edge term.
CANNY_LOW, CANNY_HIGH = 40, 120
#: Depth jump (m) that makes a label boundary an occluding contour (edge term).
DEPTH_JUMP = 0.03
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
#: Prior on every non-root joint's rotation away from rest, ``JOINT_PRIOR / 2 *
#: sum(c_k w_k^2)`` for the local rotation vector ``w`` (rad), in units of the
#: full-resolution silhouette cost (divided by 4 per pyramid level). It only
#: decides what the silhouettes cannot see: the twist of nearly round parts,
#: which the factor on the z (long) axis makes stiffer.
JOINT_PRIOR = 10.0
TWIST_PRIOR_FACTOR = 4.0
#: Where the joint prior pulls: "start" (the pose the fit starts from) or "rest".
PRIOR_CENTRE = "start"
#: Soft joint limits of the default body's parts (by name prefix; right side,
#: the left mirrors rx and rz), as ranges (deg) of the local rotation vector's
#: components (rx, ry, rz); ``None`` = unlimited. Knees and elbows bend one way
#: and barely twist, hips twist little: without them a bent knee can be faked by
#: twisting thigh and shin. Anatomical ranges as in :mod:`mvtrack.motions`.
JOINT_LIMITS_DEG = {
    "shin_r": ((-8.0, 8.0), (-5.0, 150.0), (-30.0, 30.0)),
    "forearm_r": ((-20.0, 10.0), (-150.0, 5.0), (-90.0, 90.0)),
    "thigh_r": ((-55.0, 30.0), (-130.0, 35.0), (-50.0, 50.0)),
    "chest": ((-35.0, 35.0), (-30.0, 60.0), (-45.0, 45.0)),
    "waist": ((-25.0, 25.0), (-30.0, 30.0), (-35.0, 35.0)),
    "head": ((-40.0, 40.0), (-50.0, 70.0), (-80.0, 80.0)),
}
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
#: Parts with fewer interior pixels (all views) than this get no colour model.
COLOUR_MIN_PIXELS = 30
#: Floor of a part's colour spread (grey levels per channel).
COLOUR_MIN_SPREAD = 6.0
#: Parts whose colours differ by less than this many spreads share a class.
COLOUR_MERGE_SIGMAS = 3.0
#: A pixel further than this many spreads from every part colour has no class.
COLOUR_OUTLIER_SIGMAS = 4.0
#: Consistency factor of the median absolute deviation for a Gaussian.
MAD_TO_SIGMA = 1.4826
#: Margin (px) of the box around model and foreground in which residuals are computed.
ROI_MARGIN = 3
#: The colour classes are used only if they agree with the model's labels on this
#: fraction of its pixels; then a class is kept if its recall and precision reach
#: COLOUR_MIN_QUALITY.
COLOUR_MIN_ACCURACY = 0.75
COLOUR_MIN_QUALITY = 0.5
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
# body scaling


def limb_groups(body: Body) -> dict[str, list[int]]:
    """Paired limb segments whose lengths are fitted: stem -> part indices.

    A group is every pair ``<stem>_l`` / ``<stem>_r`` (``upper_arm``, ``forearm``,
    ``thigh``, ``shin`` for the default body).
    """
    groups: dict[str, list[int]] = {}
    for j, name in enumerate(body.names):
        for suf in ("_l", "_r"):
            if name.endswith(suf):
                groups.setdefault(name[: -len(suf)], []).append(j)
    return {k: v for k, v in groups.items() if len(v) == 2}


def scale_body(body: Body, scale: float = 1.0, lengths: dict[str, float] | None = None,
               girth: float = 1.0) -> Body:
    """A body ``scale`` times larger with the listed limb groups' lengths scaled, ``girth`` times thicker.

    A length factor ``f`` of a group stretches each of its parts' meshes and
    markers along the part's z axis (the limb axis at rest) and scales the
    joint offsets of its children by ``f``. ``girth`` scales every part's mesh
    and markers across its z axis (the radii of limbs and trunk; joint offsets
    are kept). The root's rest position is kept (the pose carries the root
    position).
    """
    lengths = lengths or {}
    groups = limb_groups(body)
    unknown = set(lengths) - set(groups)
    if unknown:
        raise ValueError(f"unknown limb groups {sorted(unknown)} (have {sorted(groups)})")
    factor = np.ones(len(body.parts))
    for g, f in lengths.items():
        factor[groups[g]] = f
    parts = []
    par = body.parent_index
    for j, p in enumerate(body.parts):
        zs = np.array([girth, girth, factor[j]])
        joint = np.asarray(p.joint, float).copy()
        if par[j] >= 0:
            joint = joint * factor[par[j]] * scale
        parts.append(replace(p, joint=joint, vertices=p.vertices * zs * scale,
                             markers={k: (np.asarray(v, float) * zs * scale).tolist() for k, v in p.markers.items()},
                             shape=None))
    return Body(body.name, tuple(parts))


# ---------------------------------------------------------------------------
# per-level data


_CROSS = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], np.uint8)


@dataclass
class _ClassMask:
    """Pixels of one colour class of parts in one view at one level."""

    part_lut: np.ndarray   # (P + 1,) bool: label -> in this class
    fg: np.ndarray         # (h, w) bool
    sdf: np.ndarray
    sdf_gx: np.ndarray
    sdf_gy: np.ndarray


@dataclass
class _LevelView:
    camera: Camera
    fg: np.ndarray         # (h, w) bool
    sdf: np.ndarray        # (h, w) float32, smoothed
    sdf_gx: np.ndarray
    sdf_gy: np.ndarray
    edge_dt: np.ndarray | None = None
    edge_gx: np.ndarray | None = None
    edge_gy: np.ndarray | None = None
    classes: list = field(default_factory=list)
    fg_box: tuple[int, int, int, int] | None = None   # (y0, y1, x0, x1) of fg, None if empty
    image: np.ndarray | None = None                    # (h, w, 3) float32 colour view at this level

    def __post_init__(self):
        r = np.flatnonzero(self.fg.any(axis=1))
        c = np.flatnonzero(self.fg.any(axis=0))
        if len(r):
            self.fg_box = (int(r[0]), int(r[-1]) + 1, int(c[0]), int(c[-1]) + 1)


@dataclass(frozen=True)
class PartColours:
    """Colour model of every part, learnt from the views at a pose.

    Attributes:
        mean: (P, 3) median BGR colour of each part's interior pixels.
        spread: (P, 3) robust standard deviation per channel (floored).
        count: (P,) interior pixels used (0: no model).
        classes: groups of part indices with indistinguishable colours.
    """

    mean: np.ndarray
    spread: np.ndarray
    count: np.ndarray
    classes: list


def part_colours(views: Sequence[np.ndarray], labels: Sequence[np.ndarray], masks: Sequence[np.ndarray],
                 n_parts: int) -> PartColours:
    """Robust colour of each part from the pixels it covers, and the colour classes.

    Only interior pixels count (all four neighbours carry the same label) that
    are foreground too; the median over all views outvotes a view in which a
    misplaced part covers something else.
    """
    P = n_parts
    mean = np.zeros((P, 3))
    spread = np.full((P, 3), COLOUR_MIN_SPREAD)
    count = np.zeros(P, np.int64)
    samples: list[list[np.ndarray]] = [[] for _ in range(P)]
    for v, lab, m in zip(views, labels, masks):
        lab = np.asarray(lab)
        same = np.ones(lab.shape, bool)
        for dv, du in ((0, 1), (1, 0), (0, -1), (-1, 0)):
            same &= np.roll(lab, (dv, du), axis=(0, 1)) == lab
        ok = same & (lab > 0) & np.asarray(m, bool)
        ok[0, :] = ok[-1, :] = ok[:, 0] = ok[:, -1] = False
        vals = np.asarray(v, np.float64)[ok]
        parts = lab[ok].astype(np.int64) - 1
        for j in np.unique(parts):
            samples[j].append(vals[parts == j])
    for j in range(P):
        if not samples[j]:
            continue
        x = np.concatenate(samples[j])
        count[j] = len(x)
        if len(x) < COLOUR_MIN_PIXELS:
            count[j] = 0
            continue
        mean[j] = np.median(x, axis=0)
        spread[j] = np.maximum(MAD_TO_SIGMA * np.median(np.abs(x - mean[j]), axis=0), COLOUR_MIN_SPREAD)
    return PartColours(mean, spread, count, colour_classes(mean, spread, count))


def colour_classes(mean: np.ndarray, spread: np.ndarray, count: np.ndarray) -> list[list[int]]:
    """Group parts whose colours cannot be told apart (complete linkage).

    Two parts are alike when their median colours differ by less than
    :data:`COLOUR_MERGE_SIGMAS` typical spreads; a group only forms when all
    its members are pairwise alike (no chaining through intermediate colours).
    """
    have = [j for j in range(len(count)) if count[j] > 0]
    if not have:
        return []
    D = np.zeros((len(have), len(have)))
    for a in range(len(have)):
        for b in range(len(have)):
            ja, jb = have[a], have[b]
            typical = np.sqrt(np.mean((spread[ja] ** 2 + spread[jb] ** 2) / 2.0))
            D[a, b] = np.linalg.norm(mean[ja] - mean[jb]) / typical
    clusters = [[a] for a in range(len(have))]
    while len(clusters) > 1:
        best = None
        for x in range(len(clusters)):
            for y in range(x + 1, len(clusters)):
                d = max(D[a, b] for a in clusters[x] for b in clusters[y])
                if d < COLOUR_MERGE_SIGMAS and (best is None or d < best[0]):
                    best = (d, x, y)
        if best is None:
            break
        _, x, y = best
        clusters[x] = clusters[x] + clusters[y]
        del clusters[y]
    return sorted(sorted(have[a] for a in c) for c in clusters)




def classify_colours(view: np.ndarray, fg: np.ndarray, colours: PartColours) -> np.ndarray:
    """(H, W) int colour class of each foreground pixel (-1: none / background).

    Each pixel takes the class of the nearest part colour (in spreads), unless
    every part is further than :data:`COLOUR_OUTLIER_SIGMAS`; a 3x3 median of
    the class image removes isolated pixels.
    """
    H, W = fg.shape
    fg = np.asarray(fg, bool)
    have = np.flatnonzero(colours.count > 0)
    img = np.full((H, W), 255, np.uint8)
    if len(have) == 0 or not fg.any():
        return np.full((H, W), -1, np.int64)
    x = np.asarray(view, np.float32)[fg][:, None, :]                 # (N, 1, 3)
    d2 = (((x - colours.mean[have][None].astype(np.float32)) / colours.spread[have][None].astype(np.float32)) ** 2
          ).sum(axis=2)                                               # (N, k)
    best = np.argmin(d2, axis=1)
    part_class = np.full(len(colours.count), -1, np.int64)
    for c, members in enumerate(colours.classes):
        part_class[members] = c
    cls = part_class[have[best]]
    cls[d2[np.arange(len(best)), best] > 3.0 * COLOUR_OUTLIER_SIGMAS**2] = -1
    img[fg] = np.where(cls < 0, 255, cls).astype(np.uint8)
    img = cv2.medianBlur(img, 3)
    img[~fg] = 255
    return np.where(img == 255, -1, img.astype(np.int64))


def class_quality(class_images: Sequence[np.ndarray], labels: Sequence[np.ndarray], masks: Sequence[np.ndarray],
                  colours: PartColours) -> list[tuple[float, float]]:
    """(recall, precision) of each colour class against the region images of the current pose.

    Recall: of the foreground pixels the model gives to the class's parts, the
    fraction classified into the class; precision: of the model's pixels
    classified into the class, the fraction the model gives to its parts.
    A patterned outfit gives both low values: its colours do not tell the parts apart.
    """
    out = []
    for c, members in enumerate(colours.classes):
        lut = np.zeros(len(colours.count) + 1, bool)
        lut[np.asarray(members) + 1] = True
        tp = fn = fp = 0
        for cls_img, lab, m in zip(class_images, labels, masks):
            in_c = lut[lab] & m
            said = (cls_img == c) & (lab > 0)
            tp += int(np.count_nonzero(in_c & said))
            fn += int(np.count_nonzero(in_c & ~said))
            fp += int(np.count_nonzero(said & ~in_c))
        out.append((tp / max(tp + fn, 1), tp / max(tp + fp, 1)))
    return out


def classification_accuracy(class_images, labels, masks, colours: PartColours) -> float:
    """Fraction of the model's foreground pixels whose colour class is the class of their part."""
    part_class = np.full(len(colours.count) + 1, -2, np.int64)
    for c, members in enumerate(colours.classes):
        part_class[np.asarray(members) + 1] = c
    agree = total = 0
    for cls_img, lab, m in zip(class_images, labels, masks):
        sel = (lab > 0) & m
        agree += int(np.count_nonzero(cls_img[sel] == part_class[lab[sel]]))
        total += int(np.count_nonzero(sel))
    return agree / max(total, 1)


def _class_masks(cameras, views, masks, labels, n_parts, level, colours: PartColours | None = None):
    """Per view, the list of :class:`_ClassMask` at ``level`` of the colour classes that are reliable.

    The classes are used only if, over all views, the colour classification
    agrees with the model's labels on at least :data:`COLOUR_MIN_ACCURACY` of
    the model's foreground pixels (a patterned outfit fails); then each class
    whose recall and precision reach :data:`COLOUR_MIN_QUALITY` is kept (a
    part misplaced at the current pose lowers its own figures, so the bar is low).
    """
    if colours is None:
        colours = part_colours(views, labels, masks, n_parts)
    out = [[] for _ in cameras]
    if len(colours.classes) < 2:
        return out, colours, [], 0.0
    cls_imgs = [classify_colours(v, m, colours) for v, m in zip(views, masks)]
    quality = class_quality(cls_imgs, labels, masks, colours)
    acc = classification_accuracy(cls_imgs, labels, masks, colours)
    kept = [c for c, (rec, prec) in enumerate(quality) if min(rec, prec) >= COLOUR_MIN_QUALITY] \
        if acc >= COLOUR_MIN_ACCURACY else []
    for i, cls_img in enumerate(cls_imgs):
        for c in kept:
            lut = np.zeros(n_parts + 1, bool)
            lut[np.asarray(colours.classes[c]) + 1] = True
            fg = downscale_mask(cls_img == c, level)
            sdf, gx, gy = _smooth_gradients(signed_distance(fg))
            out[i].append(_ClassMask(lut, fg, sdf, gx, gy))
    return out, colours, [(colours.classes[c], quality[c]) for c in range(len(quality))], acc


def downscale_mask(mask: np.ndarray, level: int) -> np.ndarray:
    """(H, W) bool -> (H >> level, W >> level) bool by area averaging (>= 1/2 covered)."""
    m = np.asarray(mask, np.float32)
    for _ in range(level):
        h, w = m.shape
        m = cv2.resize(m[: h - h % 2, : w - w % 2], (w // 2, h // 2), interpolation=cv2.INTER_AREA)
    return m >= 0.5


def _downscale_colour(image: np.ndarray, level: int) -> np.ndarray:
    """(H, W, 3) -> (H >> level, W >> level, 3) float32 by area averaging."""
    c = np.asarray(image, np.float32)
    if c.ndim == 2:
        c = np.repeat(c[..., None], 3, axis=2)
    for _ in range(level):
        h, w = c.shape[:2]
        c = cv2.resize(c[: h - h % 2, : w - w % 2], (w // 2, h // 2), interpolation=cv2.INTER_AREA)
    return c


def _downscale_grey(image: np.ndarray, level: int) -> np.ndarray:
    g = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    g = np.asarray(g, np.float32)
    for _ in range(level):
        h, w = g.shape
        g = cv2.resize(g[: h - h % 2, : w - w % 2], (w // 2, h // 2), interpolation=cv2.INTER_AREA)
    return g


def _smooth_gradients(field_: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    f = cv2.GaussianBlur(field_, (0, 0), SDF_SMOOTH_SIGMA) if SDF_SMOOTH_SIGMA > 0 else field_
    gx = cv2.Sobel(f, cv2.CV_32F, 1, 0, ksize=1, scale=0.5, borderType=cv2.BORDER_REPLICATE)
    gy = cv2.Sobel(f, cv2.CV_32F, 0, 1, ksize=1, scale=0.5, borderType=cv2.BORDER_REPLICATE)
    return f, gx, gy


def _level_views(cameras: Sequence[Camera], masks: Sequence[np.ndarray], level: int,
                 views: Sequence[np.ndarray] | None, with_edges: bool) -> list[_LevelView]:
    out = []
    for i, (cam, m) in enumerate(zip(cameras, masks)):
        lc = level_camera(cam, level)
        fg = downscale_mask(m, level)
        sdf, gx, gy = _smooth_gradients(signed_distance(fg))
        lv = _LevelView(lc, fg, sdf, gx, gy)
        if views is not None:
            lv.image = _downscale_colour(views[i], level)
        if with_edges and views is not None:
            grey = np.clip(_downscale_grey(views[i], level), 0, 255).astype(np.uint8)
            edges = cv2.Canny(grey, CANNY_LOW, CANNY_HIGH)
            dt = euclidean_distance((edges == 0).astype(np.uint8))
            lv.edge_dt, lv.edge_gx, lv.edge_gy = _smooth_gradients(dt.astype(np.float32))
        out.append(lv)
    return out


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


# ---------------------------------------------------------------------------
# residuals and Jacobian rows


@dataclass
class _Terms:
    """Residuals of one evaluation (all views stacked); N residuals."""

    r: np.ndarray          # (N,) residual (level px)
    w: np.ndarray          # (N,) term weight x sampling weight
    group: np.ndarray      # (N,) view * P + part
    part: np.ndarray       # (N,) part index of the 3D point
    p_world: np.ndarray    # (N, 3) the 3D point the residual moves with
    g_world: np.ndarray    # (N, 3) d r / d p_world
    scale: np.ndarray      # (N,) Cauchy scale of each residual
    masks: list            # per view (h, w) bool model silhouette
    labels: list           # per view (h, w) uint8


def _stride_sample(n: int, cap: int) -> tuple[np.ndarray, float]:
    if n <= cap:
        return np.arange(n), 1.0
    idx = np.linspace(0, n - 1, cap).round().astype(np.int64)
    return idx, n / cap


def _points_from_pixels(cam: Camera, u: np.ndarray, v: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel centres with depths -> (p_cam (N, 3), p_world (N, 3)) (pinhole)."""
    K = cam.K
    y = (v - K[1, 2]) / K[1, 1]
    x = (u - K[0, 2] - K[0, 1] * y) / K[0, 0]
    p_cam = np.stack([x * z, y * z, z], axis=1)
    return p_cam, cam.cam_to_world(p_cam)


def _world_gradient(cam: Camera, p_cam: np.ndarray, g_img: np.ndarray) -> np.ndarray:
    """(N, 2) image-space gradient -> (N, 3) gradient w.r.t. the world point (pinhole).

    ``g_img @ J`` with the pinhole projection Jacobian ``J`` (as
    :func:`mvtrack.camera.projection_jacobian` without distortion), then into world axes.
    """
    K = cam.K
    iz = 1.0 / p_cam[:, 2]
    x, y = p_cam[:, 0] * iz, p_cam[:, 1] * iz
    gu, gv = g_img[:, 0], g_img[:, 1]
    g_cam = np.empty_like(p_cam)
    g_cam[:, 0] = gu * K[0, 0] * iz
    g_cam[:, 1] = (gu * K[0, 1] + gv * K[1, 1]) * iz
    g_cam[:, 2] = -(gu * (K[0, 0] * x + K[0, 1] * y) + gv * K[1, 1] * y) * iz
    return g_cam @ cam.R_world_cam.T


def _outline(model: np.ndarray, border: tuple[bool, bool, bool, bool] = (True,) * 4) -> np.ndarray:
    """(h, w) bool outline of a region: its pixels with a 4-neighbour outside it (beyond the box
    counts as inside), those on the box edges that are image borders (top, bottom, left, right) left out."""
    er = cv2.erode(model.astype(np.uint8), _CROSS, borderType=cv2.BORDER_REPLICATE)
    outline = model & (er == 0)
    if border[0]:
        outline[0, :] = False
    if border[1]:
        outline[-1, :] = False
    if border[2]:
        outline[:, 0] = False
    if border[3]:
        outline[:, -1] = False
    return outline


def _silhouette_terms(cam: Camera, model: np.ndarray, labels: np.ndarray, depth: np.ndarray,
                      fg: np.ndarray, sdf: np.ndarray, sdf_gx: np.ndarray, sdf_gy: np.ndarray,
                      outline_weight: float, coverage_weight: float, scale_px: float,
                      offset: tuple[int, int] = (0, 0), border: tuple[bool, bool, bool, bool] = (True,) * 4
                      ) -> list[tuple]:
    """Outline and coverage residuals of one model region against one target mask.

    All images may be a crop of the view whose top-left pixel is ``offset``
    ``(u0, v0)``; ``border`` says which crop edges (top, bottom, left, right)
    are image borders (model pixels there are not outline pixels).

    Args:
        model: (h, w) bool region of the model (its silhouette, or the pixels of
            one colour class of parts).
        labels, depth: the rendered region and depth images.
        fg, sdf, sdf_gx, sdf_gy: the target mask, its (smoothed) signed distance
            field and the field's gradients.

    Returns:
        chunks ``(r, w, part, p_world, g_world, scale)`` of (N,) / (N, 3) arrays.
    """
    chunks = []
    u0, v0 = offset
    vv, uu = np.nonzero(_outline(model, border))
    if len(uu) and outline_weight > 0:
        idx, sw = _stride_sample(len(uu), MAX_OUTLINE_PER_VIEW)
        vv, uu = vv[idx], uu[idx]
        part = labels[vv, uu].astype(np.int64) - 1
        p_cam, p_world = _points_from_pixels(cam, (uu + u0).astype(float), (vv + v0).astype(float),
                                             depth[vv, uu].astype(float))
        r = sdf[vv, uu].astype(float) + 0.5
        g = np.stack([sdf_gx[vv, uu], sdf_gy[vv, uu]], 1).astype(float)
        chunks.append((r, np.full(len(r), outline_weight * sw), part, p_world,
                       _world_gradient(cam, p_cam, g), np.full(len(r), scale_px)))
    # coverage: target pixels outside the region, pulled by their nearest region pixel
    unc = fg & ~model
    qv, qu = np.nonzero(unc)
    if len(qu) and model.any() and coverage_weight > 0:
        idx, sw = _stride_sample(len(qu), MAX_COVERAGE_PER_VIEW)
        qv, qu = qv[idx], qu[idx]
        _, lab = cv2.distanceTransformWithLabels((~model).astype(np.uint8), cv2.DIST_L2, 5,
                                                 labelType=cv2.DIST_LABEL_PIXEL)
        mv, mu = np.nonzero(model)           # raster order = label order
        k = lab[qv, qu].astype(np.int64) - 1
        mv, mu = mv[k], mu[k]
        d = np.stack([qu - mu, qv - mv], 1).astype(float)
        dist = np.linalg.norm(d, axis=1)
        n = d / np.maximum(dist, 1e-9)[:, None]
        part = labels[mv, mu].astype(np.int64) - 1
        p_cam, p_world = _points_from_pixels(cam, (mu + u0).astype(float), (mv + v0).astype(float),
                                             depth[mv, mu].astype(float))
        chunks.append((dist, np.full(len(dist), coverage_weight * sw), part, p_world,
                       _world_gradient(cam, p_cam, -n), np.full(len(dist), scale_px)))
    return chunks


def _view_terms(i: int, lv: _LevelView, labels: np.ndarray, depth: np.ndarray, n_parts: int,
                options: FitOptions, use_edges: bool, scale_px: float) -> dict[str, np.ndarray]:
    """Residuals of one view (see the module docstring); computed in the box around model and foreground."""
    cam = lv.camera
    H, W = labels.shape
    full_model = labels > 0
    rows_any = np.flatnonzero(full_model.any(axis=1))
    cols_any = np.flatnonzero(full_model.any(axis=0))
    if len(rows_any) == 0:
        return {}
    y0, y1, x0, x1 = rows_any[0], rows_any[-1] + 1, cols_any[0], cols_any[-1] + 1
    if lv.fg_box is not None:
        y0, y1 = min(y0, lv.fg_box[0]), max(y1, lv.fg_box[1])
        x0, x1 = min(x0, lv.fg_box[2]), max(x1, lv.fg_box[3])
    y0, x0 = max(0, y0 - ROI_MARGIN), max(0, x0 - ROI_MARGIN)
    y1, x1 = min(H, y1 + ROI_MARGIN), min(W, x1 + ROI_MARGIN)
    roi = (slice(y0, y1), slice(x0, x1))
    border = (y0 == 0, y1 == H, x0 == 0, x1 == W)
    labels_c, depth_c = labels[roi], depth[roi]
    model = full_model[roi]
    terms = _silhouette_terms
    if FAST_TERMS:
        from .fitterms import silhouette_terms as terms
    chunks = terms(cam, model, labels_c, depth_c, lv.fg[roi], lv.sdf[roi], lv.sdf_gx[roi],
                   lv.sdf_gy[roi], options.outline_weight, options.coverage_weight, scale_px, (x0, y0), border)
    # colour classes: the same terms per group of similarly coloured parts
    for cls in lv.classes:
        region = cls.part_lut[labels_c]
        chunks += terms(cam, region, labels_c, depth_c, cls.fg[roi], cls.sdf[roi], cls.sdf_gx[roi],
                        cls.sdf_gy[roi], options.colour_weight, options.colour_weight, scale_px, (x0, y0), border)
    # edges: occluding contours inside the silhouette against image edges
    if use_edges and lv.edge_dt is not None:
        lab = labels.astype(np.int32)            # full view (the box above is for the silhouettes)
        dep = np.where(full_model, depth, np.inf)
        occl = np.zeros_like(full_model)
        for dv, du in ((0, 1), (1, 0), (0, -1), (-1, 0)):
            nb_lab = np.roll(lab, (-dv, -du), axis=(0, 1))
            nb_dep = np.roll(dep, (-dv, -du), axis=(0, 1))
            occl |= full_model & (nb_lab > 0) & (nb_lab != lab) & (nb_dep > depth + DEPTH_JUMP)
        occl[0, :] = occl[-1, :] = False
        occl[:, 0] = occl[:, -1] = False
        ev, eu = np.nonzero(occl)
        if len(eu):
            idx, sw = _stride_sample(len(eu), MAX_OUTLINE_PER_VIEW)
            ev, eu = ev[idx], eu[idx]
            part = labels[ev, eu].astype(np.int64) - 1
            p_cam, p_world = _points_from_pixels(cam, eu.astype(float), ev.astype(float), depth[ev, eu].astype(float))
            r = lv.edge_dt[ev, eu].astype(float)
            g = np.stack([lv.edge_gx[ev, eu], lv.edge_gy[ev, eu]], 1).astype(float)
            chunks.append((r, np.full(len(r), options.edge_weight * sw), part, p_world,
                           _world_gradient(cam, p_cam, g), np.full(len(r), EDGE_SCALE_PX)))
    if not chunks:
        return {}
    r, wt, part, pw, gw, sc = (np.concatenate(c) for c in zip(*chunks))
    return {"r": r, "w": wt, "part": part, "group": i * n_parts + part, "p_world": pw, "g_world": gw,
            "scale": sc}


def _evaluate(renderer, lviews: list[_LevelView], T: np.ndarray, n_parts: int, options: FitOptions,
              use_edges: bool, scale_px: float) -> _Terms:
    keys = ("r", "w", "part", "group", "p_world", "g_world", "scale")
    acc = {k: [] for k in keys}
    masks, labels_all = [], []
    for i, lv in enumerate(lviews):
        labels, depth = renderer.render(T, i)
        masks.append(labels > 0)
        labels_all.append(labels)
        t = _view_terms(i, lv, labels, depth, n_parts, options, use_edges, scale_px)
        for k in keys:
            if t:
                acc[k].append(t[k])
    if not acc["r"]:
        z = np.zeros(0)
        return _Terms(z, z, z.astype(np.int64), z.astype(np.int64), np.zeros((0, 3)), np.zeros((0, 3)), z,
                      masks, labels_all)
    cat = {k: np.concatenate(v) for k, v in acc.items()}
    return _Terms(cat["r"], cat["w"], cat["group"], cat["part"], cat["p_world"], cat["g_world"],
                  cat["scale"], masks, labels_all)


def _cauchy(r: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cauchy loss ``c^2/2 log(1 + (r/c)^2)`` and its IRLS weight ``1/(1 + (r/c)^2)``."""
    q = (r / c) ** 2
    return 0.5 * c * c * np.log1p(q), 1.0 / (1.0 + q)


def _group_weights(terms: _Terms, n_views: int, n_parts: int, scale_px: float) -> np.ndarray:
    """(n_views * n_parts,) weights: 1, or less for a group far off the other views."""
    G = np.ones(n_views * n_parts)
    if len(terms.r) == 0:
        return G
    a = np.abs(terms.r)
    # each group's median at once: sorted by group, then by |r| within the group; the middle
    # element(s) of each run (the same values as np.median of each group: 0.5 (x + y) is exact)
    order = np.lexsort((a, terms.group))
    g_sorted, a_sorted = terms.group[order], a[order]
    groups = np.arange(n_views * n_parts)
    starts = np.searchsorted(g_sorted, groups)
    cnt = np.searchsorted(g_sorted, groups, side="right") - starts
    lo = np.clip(starts + (cnt - 1) // 2, 0, len(a) - 1)
    hi = np.clip(starts + cnt // 2, 0, len(a) - 1)
    med = np.where(cnt >= GROUP_MIN_COUNT, 0.5 * (a_sorted[lo] + a_sorted[hi]), np.nan)
    med = med.reshape(n_views, n_parts)
    for j in range(n_parts):
        col = med[:, j]
        ok = np.isfinite(col)
        if ok.sum() < 3:
            continue
        ref = max(float(np.median(col[ok])), scale_px)
        for c in np.flatnonzero(ok):
            if col[c] > GROUP_OUTLIER_RATIO * ref:
                G[c * n_parts + j] = (GROUP_OUTLIER_RATIO * ref / col[c]) ** 2
    return G


def _cost(terms: _Terms, G: np.ndarray) -> float:
    if len(terms.r) == 0:
        return 0.0
    rho, _ = _cauchy(terms.r, terms.scale)
    return float(np.sum(terms.w * G[terms.group] * rho))


class _Kinematics:
    """Column geometry for the point Jacobian of many points at once."""

    def __init__(self, body: Body):
        lay = body.layout
        self.n = lay.n
        self.col_part, self.col_code = lay.column_arrays()
        P = len(body.parts)
        self.chain_mask = np.zeros((P, lay.n), bool)
        for j in range(P):
            self.chain_mask[j, lay.chain_columns(j)] = True

    def rows(self, T: np.ndarray, part: np.ndarray, p_world: np.ndarray, g_world: np.ndarray) -> np.ndarray:
        """(N, n) d r / d delta given d r / d p_world (N, 3) (the paper's eq. 8 chained)."""
        Rk = T[self.col_part, :3, :3]                                   # (n, 3, 3)
        ok = T[self.col_part, :3, 3]                                    # (n, 3)
        is_rot = self.col_code >= 3
        axis = Rk[np.arange(self.n), :, self.col_code % 3]              # (n, 3)
        # translation columns: dp = axis; rotation columns: dp = axis x (p - o), and
        # g . (a x (p - o)) = a . (p x g) - g . (a x o)
        rot = np.cross(p_world, g_world) @ axis.T - g_world @ np.cross(axis, ok).T
        rows = np.where(is_rot[None, :], rot, g_world @ axis.T)
        return rows * self.chain_mask[part]


def _shape_rows(body: Body, T: np.ndarray, groups: list[list[int]], part: np.ndarray,
                p_world: np.ndarray, g_world: np.ndarray) -> np.ndarray:
    """(N, 2 + G) d r / d (log scale, log length factors, log girth) for points fixed on their parts.

    Scaling the body by ``s`` about its root moves a point by ``(p - t_root) d log s``;
    a length factor of group ``G`` moves it along every joint offset in its chain
    whose parent is in ``G``, and along the part's own z axis if the part is in ``G``;
    the girth moves it away from its part's z axis, by its offset across that axis.
    """
    P = len(body.parts)
    root = int(np.flatnonzero(body.parent_index < 0)[0])
    out = np.empty((len(part), 2 + len(groups)))
    out[:, 0] = np.einsum("nd,nd->n", g_world, p_world - T[root, :3, 3])
    par = body.parent_index
    off = body.joint_offsets
    zax = T[part, :3, 2]                                                 # (N, 3)
    pz = np.einsum("nd,nd->n", zax, p_world - T[part, :3, 3])
    for gi, members in enumerate(groups):
        inG = np.zeros(P, bool)
        inG[members] = True
        V = np.zeros((P, 3))
        for k in range(P):
            for a in body.ancestors[k]:
                if par[a] >= 0 and inG[par[a]]:
                    V[k] += T[par[a], :3, :3] @ off[a]
        d = V[part] + np.where(inG[part], pz, 0.0)[:, None] * zax
        out[:, 1 + gi] = np.einsum("nd,nd->n", g_world, d)
    out[:, -1] = np.einsum("nd,nd->n", g_world, p_world - T[part, :3, 3] - pz[:, None] * zax)
    return out


def _inv_right_jacobian(w: np.ndarray) -> np.ndarray:
    """(3,) rotation vector -> (3, 3) ``d log(exp(w) exp(d)) / d d`` at ``d = 0``."""
    from .rotations import skew

    th = float(np.linalg.norm(w))
    K = skew(w)
    if th < 1e-6:
        return np.eye(3) + 0.5 * K + K @ K / 12.0
    c = 1.0 / th**2 - (1.0 + np.cos(th)) / (2.0 * th * np.sin(th)) if th < np.pi - 1e-6 else 1.0 / th**2
    return np.eye(3) + 0.5 * K + c * (K @ K)


def joint_limits(body: Body) -> np.ndarray:
    """(P, 3, 2) limits (rad) of every part's local rotation vector (-inf/inf where free).

    From :data:`JOINT_LIMITS_DEG` by part name (``_l`` parts mirror the ``_r``
    entry's rx and rz); the root and unknown parts are free.
    """
    lim = np.tile(np.array([-np.inf, np.inf]), (len(body.parts), 3, 1))
    for j, name in enumerate(body.names):
        if body.parent_index[j] < 0:
            continue
        key, mirror = name, False
        if name not in JOINT_LIMITS_DEG and name.endswith("_l") and name[:-2] + "_r" in JOINT_LIMITS_DEG:
            key, mirror = name[:-2] + "_r", True
        if key not in JOINT_LIMITS_DEG:
            continue
        rng = np.radians(np.array(JOINT_LIMITS_DEG[key], float))
        if mirror:
            rng[0] = -rng[0][::-1]
            rng[2] = -rng[2][::-1]
        lim[j] = rng
    return lim


def _rotvecs(R: np.ndarray) -> np.ndarray:
    """(P, 3, 3) rotations -> (P, 3) rotation vectors (batched; exact near a half turn too)."""
    from .rotations import log_so3

    cos = np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) * 0.5, -1.0, 1.0)
    th = np.arccos(cos)
    v = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], 1)
    s = np.where(th < 1e-6, 0.5, th / (2.0 * np.sin(np.maximum(th, 1e-12))))
    w = v * s[:, None]
    for j in np.flatnonzero(th > np.pi - 1e-3):
        w[j] = log_so3(R[j])
    return w


def _local_rotvecs(body: Body, pose: Pose) -> np.ndarray:
    """(P, 3) rotation vectors of the local rotations (from rest)."""
    return _rotvecs(pose.R_local)


def _prior_vecs(pose: Pose, reference: np.ndarray | None) -> np.ndarray:
    """(P, 3) rotation vectors of the local rotations relative to ``reference`` (None: rest)."""
    if reference is None:
        return _rotvecs(pose.R_local)
    return _rotvecs(np.swapaxes(reference, 1, 2) @ pose.R_local)


def joint_prior_cost(body: Body, pose: Pose, twist_factor: float = TWIST_PRIOR_FACTOR,
                     limit_weight: float = 0.0, limits: np.ndarray | None = None,
                     reference: np.ndarray | None = None) -> float:
    """The cost of :func:`joint_prior` alone."""
    free = body.parent_index >= 0
    c = np.array([1.0, 1.0, twist_factor])
    u = _prior_vecs(pose, reference)
    cost = 0.5 * float(np.sum(c * u[free] ** 2))
    if limit_weight > 0:
        w = _local_rotvecs(body, pose)
        lim = joint_limits(body) if limits is None else limits
        viol = np.maximum(w - lim[..., 1], 0.0) + np.minimum(w - lim[..., 0], 0.0)
        cost += 0.5 * limit_weight * float(np.sum(viol[free] ** 2))
    return cost


def joint_prior(body: Body, pose: Pose, twist_factor: float = TWIST_PRIOR_FACTOR,
                limit_weight: float = 0.0, limits: np.ndarray | None = None,
                reference: np.ndarray | None = None) -> tuple[float, np.ndarray, np.ndarray]:
    """Prior on the local rotations of the non-root parts, and soft joint limits.

    ``1/2 sum_j sum_k c_k u_jk^2`` with ``c = (1, 1, twist_factor)`` for the
    rotation vectors ``u_j`` of each local rotation relative to ``reference``
    ((P, 3, 3) local rotations; None: the rest pose), plus ``limit_weight / 2``
    times the squared excess of each component of the local rotation vector
    over its :func:`joint_limits`. Returns the cost, its gradient (n,) and its
    Gauss-Newton Hessian (n, n) with respect to the motion vector.
    """
    from .body import DOF_NAMES

    lay = body.layout
    c = np.array([1.0, 1.0, twist_factor])
    lim = joint_limits(body) if limits is None else limits
    W = _local_rotvecs(body, pose)
    U = W if reference is None else _prior_vecs(pose, reference)
    cost = 0.0
    g = np.zeros(lay.n)
    H = np.zeros((lay.n, lay.n))
    for j, part in enumerate(body.parts):
        if body.parent_index[j] < 0:
            continue
        w, u = W[j], U[j]
        viol = np.maximum(w - lim[j, :, 1], 0.0) + np.minimum(w - lim[j, :, 0], 0.0)
        cost += 0.5 * float(np.sum(c * u * u)) + 0.5 * limit_weight * float(np.sum(viol * viol))
        sl = lay.part_slice(j)
        if sl.stop == sl.start:
            continue
        axes = [DOF_NAMES.index(d) - 3 for d in part.dof]
        Ju = _inv_right_jacobian(u)[:, axes]         # (3, k): d u / d delta
        Jw = Ju if reference is None else _inv_right_jacobian(w)[:, axes]
        active = (viol != 0.0).astype(float) * limit_weight
        g[sl] = Ju.T @ (c * u) + Jw.T @ (active * viol)
        H[sl, sl] = Ju.T @ (c[:, None] * Ju) + Jw.T @ (active[:, None] * Jw)
    return cost, g, H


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


# ---------------------------------------------------------------------------
# the fit


#: Bodies whose meshes were checked for closedness (id -> (body, closed)); the check (trimesh's
#: is_volume of every part) took 16 ms of every renderer a fit made: 1 s of the bench walk's 18 re-fits.
_CLOSED: dict[int, tuple[Body, bool]] = {}
_CLOSED_MAX = 16


def _meshes_closed(body: Body) -> bool:
    """:func:`mvtrack.render._meshes_are_closed` of ``body``, computed once per body object."""
    from .render import _meshes_are_closed

    hit = _CLOSED.get(id(body))
    if hit is not None and hit[0] is body:   # the body is held, so its id is not reused meanwhile
        return hit[1]
    closed = _meshes_are_closed(body)
    if len(_CLOSED) >= _CLOSED_MAX:
        _CLOSED.pop(next(iter(_CLOSED)))
    _CLOSED[id(body)] = (body, closed)
    return closed


def _fk_from(body: Body, pose: Pose, ref_pose: Pose, ref_T: np.ndarray) -> np.ndarray:
    """``forward_kinematics(body, pose)`` bit for bit, given ``ref_T`` of a pose ``ref_pose`` that
    differs in a few local rotations: only the parts below a changed joint are recomputed (with
    :func:`mvtrack.kinematics.forward_kinematics`'s own arithmetic; tested equal bitwise)."""
    if not np.array_equal(pose.t_root, ref_pose.t_root):
        return forward_kinematics(body, pose)
    dirty = (pose.R_local != ref_pose.R_local).any(axis=(1, 2))
    T = ref_T.copy()
    if not dirty.any():
        return T
    par = body.parent_index
    for j in range(int(np.argmax(dirty)), len(body.parts)):
        if par[j] >= 0 and dirty[par[j]]:
            dirty[j] = True
        if dirty[j]:
            place_part(body, pose, T, j)
    return T


class _SilhouetteRenderer:
    """Silhouettes (``labels > 0``) of a numba :class:`~mvtrack.render.Renderer`'s views, equal to
    its renders', re-rasterising only the parts whose pose differs from a base pose.

    A silhouette is the union of the parts' coverages, and the rasteriser's coverage of a
    triangle depends on nothing but that triangle (the depth test only picks the label): the
    silhouette at ``T`` is the silhouette of the parts that did not move (rendered once per base
    pose and set of moved parts) united with the moved parts' own render. The moved parts are
    the parts whose ``T`` differs from the base's in any bit; their camera poses are the rows of
    the product the renderer itself forms, so every vertex lands on the same pixel. The limb
    search scores hundreds of candidates that each move one limb: measured on the bench walk's
    re-fits, the search's renders 2.5 -> ~1 s.
    """

    def __init__(self, renderer, body: Body):
        from . import raster

        self._raster = raster
        self.r = renderer
        self.body = body
        self.P = len(body.parts)
        self._packs: dict = {}
        self._base: np.ndarray | None = None
        self._static: dict = {}

    def _pack(self, parts: tuple):
        if parts not in self._packs:
            self._packs[parts] = self._raster.pack_meshes([(self.body.parts[j].vertices, self.body.parts[j].faces)
                                                           for j in parts])
        return self._packs[parts]

    def _render(self, T: np.ndarray, parts: tuple) -> list[np.ndarray]:
        r = self.r
        if not parts:
            return [np.zeros((c.height, c.width), bool) for c in r.cameras]
        v, vp, f, fl = self._pack(parts)
        sel = list(parts)
        out = []
        for i, cam in enumerate(r.cameras):
            T_cam_part = np.ascontiguousarray(r._T_cam_world[i] @ T)     # as Renderer._numba_render forms it
            labels, _ = self._raster.render_view(v, vp, f, fl, np.ascontiguousarray(T_cam_part[sel]), r._K[i],
                                                 cam.width, cam.height, r.near, r.cull_back)
            out.append(labels > 0)
        return out

    def masks(self, T: np.ndarray, T_base: np.ndarray) -> list[np.ndarray]:
        """Per view (H, W) bool silhouette at ``T``; ``T_base``: the pose the candidates vary."""
        if self._base is None or not np.array_equal(self._base, T_base):
            self._base = T_base.copy()
            self._static = {}
        moved = tuple(int(j) for j in np.flatnonzero((T != T_base).any(axis=(1, 2))))
        if len(moved) * 2 > self.P:
            return self._render(T, tuple(range(self.P)))
        if moved not in self._static:
            self._static[moved] = self._render(T_base, tuple(j for j in range(self.P) if j not in moved))
        static = self._static[moved]
        if not moved:
            return [m.copy() for m in static]
        return [a | b for a, b in zip(static, self._render(T, moved))]


def _make_renderer(body: Body, cameras: Sequence[Camera], cull_back: bool | None = None):
    """The numba region renderer (the fit makes many: its info line is held back)."""
    from .render import Renderer

    if cull_back is None:
        cull_back = _meshes_closed(body)
    rlog = logging.getLogger("mvtrack.render")
    level = rlog.level
    rlog.setLevel(max(level, logging.WARNING))
    try:
        return Renderer(body, cameras, backend="numba", cull_back=cull_back)
    finally:
        rlog.setLevel(level)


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


# ---------------------------------------------------------------------------
# overlays for checking by eye (the paper's Fig. 10)

#: Colour (BGR) of the model outline and of the foreground outline in overlays.
OUTLINE_BGR = (0, 255, 255)
FOREGROUND_BGR = (255, 0, 255)
#: Opacity of the part labels painted over the view.
LABEL_ALPHA = 0.4


def label_palette(n_parts: int) -> np.ndarray:
    """(n_parts + 1, 3) uint8 BGR colours, index 0 (background) black; fixed hues."""
    hues = (np.arange(n_parts) * 0.61803398875) % 1.0
    hsv = np.stack([hues * 179, np.full(n_parts, 200), np.full(n_parts, 255)], 1).astype(np.uint8)
    bgr = cv2.cvtColor(hsv[None], cv2.COLOR_HSV2BGR)[0]
    return np.concatenate([np.zeros((1, 3), np.uint8), bgr])


def overlay_image(view: np.ndarray, labels: np.ndarray, foreground: np.ndarray | None = None) -> np.ndarray:
    """The view with the model's part labels blended in, its outline, and the foreground outline.

    Args:
        view: (H, W, 3) BGR uint8 (or (H, W) grey).
        labels: (H, W) uint8 region image of the model.
        foreground: optional (H, W) bool silhouette whose outline is drawn too.

    Returns:
        (H, W, 3) BGR uint8.
    """
    img = view if view.ndim == 3 else cv2.cvtColor(view, cv2.COLOR_GRAY2BGR)
    out = img.astype(np.float32)
    pal = label_palette(int(labels.max()) if labels.size else 0).astype(np.float32)
    m = labels > 0
    out[m] = (1 - LABEL_ALPHA) * out[m] + LABEL_ALPHA * pal[labels[m]]
    out = np.clip(out, 0, 255).astype(np.uint8)
    if foreground is not None:
        fg = np.asarray(foreground, np.uint8)
        edge = fg & (cv2.erode(fg, _CROSS) == 0)
        out[edge.astype(bool)] = FOREGROUND_BGR
    mm = m.astype(np.uint8)
    edge = mm & (cv2.erode(mm, _CROSS) == 0)
    out[edge.astype(bool)] = OUTLINE_BGR
    return out


# ---------------------------------------------------------------------------
# a guess from the silhouettes alone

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
