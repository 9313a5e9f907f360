"""Image preprocessing for the tracker: grey, undistortion, gradients, pyramids.

Pure functions on numpy arrays (OpenCV for the pixel loops); no I/O.

Conventions (CONVENTIONS.md section 1): pixel ``(u, v)`` with the centre of the
top-left pixel at ``(0, 0)``; images ``(H, W)``; the tracker works on float32
grey images in grey levels ``[0, 255]``.

Pyramids halve the image by a Gaussian blur followed by 2x2 averaging
(``cv2.INTER_AREA`` at exactly one half), so that level pixel centres map as
``u' = (u + 0.5) / 2 - 0.5``, which is what :meth:`Camera.scaled` assumes
(``cv2.pyrDown`` would map ``u' = u / 2``, a quarter-pixel shift). An odd row or
column is cropped before halving so the scale is exactly one half.

Gradients are central differences ``(I[u+1] - I[u-1]) / 2`` (replicated border);
sampled bilinearly at a sub-pixel position they approximate the derivative of
the bilinear interpolant of the image to second order, which is what the
equation builder linearises.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from numba import njit

from .camera import Camera

#: Standard deviation (level-0 pixels of the finer level) of the Gaussian blur before
#: each halving; 1.0 suppresses aliasing of the 2x2 average without washing out texture.
PYRAMID_SIGMA = 1.0

#: Taps of that blur (5 = +-2 sigma; a wider kernel changes the levels by < 1 grey level and costs 2x).
PYRAMID_TAPS = 5

#: Smallest side (pixels) a pyramid level may have; coarser levels are not built.
MIN_LEVEL_SIDE = 16


def to_grey(view: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """BGR uint8 (H, W, 3) or grey (H, W) -> float32 grey (H, W) in [0, 255]."""
    if view.ndim == 3:
        if view.shape[2] == 1:
            grey = view[:, :, 0]
        else:
            grey = cv2.cvtColor(view, cv2.COLOR_BGR2GRAY)
    else:
        grey = view
    if out is None:
        return grey.astype(np.float32)
    np.copyto(out, grey, casting="unsafe")
    return out


class Undistorter:
    """Undistortion of one camera's views onto the same ``K`` without distortion, optionally halved.

    ``level`` > 0 first halves the view that many times (:func:`half`, the pyramid's own step), so
    the output is the view of :func:`level_camera` (``K`` scaled as :meth:`Camera.scaled`, the
    distortion coefficients unchanged: they act on normalised coordinates), then undistorts it.
    The maps come from ``cv2.initUndistortRectifyMap`` with the new camera matrix equal to that
    ``K``; :attr:`camera` is the pinhole camera of the output (``dist`` zero). A camera without
    distortion at level 0 passes images through (:attr:`identity`).
    """

    def __init__(self, camera: Camera, level: int = 0):
        if int(level) != level or level < 0:
            raise ValueError(f"level: expected a non-negative integer, got {level!r}")
        self.source = camera
        self.level = int(level)
        src = level_camera(camera, self.level)
        self.camera = src.replace(dist=np.zeros(5))
        self._remap = camera.has_distortion
        self.identity = not self._remap and self.level == 0
        if self._remap:
            self.map1, self.map2 = cv2.initUndistortRectifyMap(
                np.asarray(src.K, float), np.asarray(src.dist, float), None,
                np.asarray(src.K, float), src.size, cv2.CV_16SC2)

    def __call__(self, image: np.ndarray) -> np.ndarray:
        """(H, W[, C]) of the source camera -> the undistorted (h, w[, C]) of :attr:`camera`, same dtype."""
        if self.identity:
            return image
        for _ in range(self.level):
            image = half(image)
        if not self._remap:
            return image
        return cv2.remap(image, self.map1, self.map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def gradients(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Central-difference gradients of a float32 (H, W) image: (gx, gy), both (H, W) float32.

    ``gx[v, u] = (I[v, u+1] - I[v, u-1]) / 2``, replicated border (one-sided half there).
    """
    img = np.asarray(image, np.float32)
    gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=1, scale=0.5, borderType=cv2.BORDER_REPLICATE)
    gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=1, scale=0.5, borderType=cv2.BORDER_REPLICATE)
    return gx, gy


@njit(cache=True, fastmath=True, nogil=True)
def _fill_stack(img, out):
    h, w = img.shape
    for v in range(h):
        vm = v - 1 if v > 0 else 0
        vp = v + 1 if v < h - 1 else h - 1
        for u in range(w):
            um = u - 1 if u > 0 else 0
            up = u + 1 if u < w - 1 else w - 1
            out[v, u, 0] = img[v, u]
            out[v, u, 1] = 0.5 * (img[v, up] - img[v, um])
            out[v, u, 2] = 0.5 * (img[vp, u] - img[vm, u])


def gradient_stack(image: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """(h, w) float32 -> (h, w, 3) float32 interleaved (image, gx, gy), gradients as :func:`gradients`.

    The layout the equation builder samples (the three values of a pixel side by side).
    """
    img = np.ascontiguousarray(image, np.float32)
    if out is None:
        out = np.empty(img.shape + (3,), np.float32)
    _fill_stack(img, out)
    return out


def half(image: np.ndarray, sigma: float = PYRAMID_SIGMA) -> np.ndarray:
    """One pyramid step: blur, crop to even size, 2x2 average. (H, W) -> (H//2, W//2)."""
    h, w = image.shape[:2]
    blurred = (cv2.GaussianBlur(image, (PYRAMID_TAPS, PYRAMID_TAPS), sigma, borderType=cv2.BORDER_REPLICATE)
               if sigma > 0 else image)
    blurred = blurred[: h - h % 2, : w - w % 2]
    return cv2.resize(blurred, (w // 2, h // 2), interpolation=cv2.INTER_AREA)


def level_camera(camera: Camera, level: int) -> Camera:
    """The camera of pyramid level ``level`` (level 0 = the camera itself)."""
    if level == 0:
        return camera
    w, h = camera.size
    for _ in range(level):
        w, h = w // 2, h // 2
    return camera.scaled(0.5**level).replace(size=(w, h))


def max_levels(size: tuple[int, int], min_side: int = MIN_LEVEL_SIDE) -> int:
    """How many pyramid levels an image of ``size`` (w, h) supports."""
    w, h = size
    n = 1
    while min(w // 2, h // 2) >= min_side:
        w, h = w // 2, h // 2
        n += 1
    return n


@dataclass
class Level:
    """One pyramid level of one view.

    Attributes:
        image: (h, w) float32 grey.
        gx, gy: (h, w) float32 central-difference gradients of ``image``.
        camera: the level's pinhole camera.
    """

    image: np.ndarray
    gx: np.ndarray
    gy: np.ndarray
    camera: Camera


def build_pyramid(image: np.ndarray, camera: Camera, levels: int,
                  with_gradients: bool = True) -> list[Level]:
    """Gaussian pyramid of a float32 (H, W) image; ``levels`` levels, finest first.

    ``camera`` must be pinhole (undistorted views) and match the image size.
    Gradients are computed per level when ``with_gradients`` (else ``gx``/``gy``
    are None).
    """
    img = np.asarray(image, np.float32)
    if img.shape != (camera.height, camera.width):
        raise ValueError(f"image {img.shape[1]}x{img.shape[0]} does not match camera "
                         f"{camera.name} {camera.width}x{camera.height}")
    out = []
    cam = camera
    for lev in range(levels):
        if lev > 0:
            img = half(img)
            cam = level_camera(camera, lev)
        gx, gy = gradients(img) if with_gradients else (None, None)
        out.append(Level(img, gx, gy, cam))
    return out


def bilinear(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear samples of (H, W) ``image`` at (N,) positions (numpy, float64).

    Positions are clamped to the image; this is the sampler the equation
    builder uses (same formula), exposed for tests and the numpy reference.
    """
    h, w = image.shape
    u = np.clip(np.asarray(u, float), 0.0, w - 1.000001)
    v = np.clip(np.asarray(v, float), 0.0, h - 1.000001)
    u0 = np.floor(u).astype(np.int64)
    v0 = np.floor(v).astype(np.int64)
    a = u - u0
    b = v - v0
    img = np.asarray(image, np.float64)
    return ((1 - b) * ((1 - a) * img[v0, u0] + a * img[v0, u0 + 1])
            + b * ((1 - a) * img[v0 + 1, u0] + a * img[v0 + 1, u0 + 1]))
