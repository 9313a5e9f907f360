"""What a fit knows of the views at one pyramid level: the masks and their distance fields.

:func:`_level_views` downscales each view's foreground mask to a level
(:func:`downscale_mask`) and keeps it with its smoothed signed distance field
and the field's gradients (with the views also the colour view and the
distance transform of its edges) as a :class:`_LevelView`; :func:`_class_masks`
does the same for each reliable colour class of the parts
(:mod:`mvtrack.partcolours`). Pure array code.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import cv2
import numpy as np

from .camera import Camera
from .imageops import level_camera
from .partcolours import PartColours, class_quality, classification_accuracy, classify_colours, part_colours
from .silhouette import euclidean_distance, signed_distance

# ---- tuning constants ---------------------------------------------------------
#: Gaussian smoothing (px) of the signed distance field before its gradient.
SDF_SMOOTH_SIGMA = 0.7
#: Canny thresholds (grey levels) of the optional edge term.
CANNY_LOW, CANNY_HIGH = 40, 120
#: The colour classes are used only if they agree with the model's labels on this
#: fraction of its pixels; then a class is kept if its recall and precision reach
#: COLOUR_MIN_QUALITY.
COLOUR_MIN_ACCURACY = 0.75
COLOUR_MIN_QUALITY = 0.5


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
