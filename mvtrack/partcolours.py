"""Colour classes of the body parts, learnt from the views at a pose.

:func:`part_colours` takes a robust colour of each part from the pixels the
model covers in every view and groups the parts whose colours cannot be told
apart (:func:`colour_classes`); :func:`classify_colours` gives each foreground
pixel the class of the nearest part colour, and :func:`class_quality` and
:func:`classification_accuracy` say how well the classes agree with the
model's labels. fit-init's colour-class terms are built on them
(:func:`mvtrack.fitlevels._class_masks`). Pure array code.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from .robuststats import MAD_TO_SIGMA

# ---- tuning constants ---------------------------------------------------------
#: Parts with fewer interior pixels (all views) than this get no colour model.
COLOUR_MIN_PIXELS = 30
#: Floor of a part's colour spread (grey levels per channel).
COLOUR_MIN_SPREAD = 6.0
#: Parts whose colours differ by less than this many spreads share a class.
COLOUR_MERGE_SIGMAS = 3.0
#: A pixel further than this many spreads from every part colour has no class.
COLOUR_OUTLIER_SIGMAS = 4.0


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
