"""Overlays of a fit for checking it by eye (the paper's Fig. 10).

:func:`overlay_image` blends the model's part labels (:func:`label_palette`)
into a view and draws the model's outline and the foreground's.
"""

from __future__ import annotations

import cv2
import numpy as np

from .fitresiduals import _CROSS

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
