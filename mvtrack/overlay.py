"""The body model drawn over the video (like the paper's Fig. 11).

For each camera the part regions come from the :class:`~mvtrack.render.Renderer`
(pinhole). A camera with lens distortion is rendered as a larger pinhole view
and warped into the raw video's pixels (``cv2.remap`` with the camera's own
distortion model), so the overlay lies on the raw, distorted video.

Each view gets the part regions in translucent part colours and the part
outlines (silhouette and the borders between parts) in full colour; the views
are put together as in the quad video (or in a grid for separate videos), with
the frame number and the pose status written in the top-left corner.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass
from typing import Callable, Iterable, Sequence

import numpy as np

from .errors import InputError, OutputError
from .fileio import atomic_tmp_path, commit_tmp, ensure_parent
from .posefile import PoseFrame

log = logging.getLogger(__name__)

#: Largest extra border (fraction of the view size, per side) rendered to cover
#: the raw corners of a distorted camera.
MAX_DISTORTION_PAD = 0.5
#: Codec per overlay file extension (lossy is fine for viewing).
CODEC_BY_EXT = {".mp4": "mp4v", ".avi": "mjpg", ".mkv": "ffv1", ".mov": "mp4v"}


@dataclass(frozen=True)
class OverlayStyle:
    """How the model is drawn.

    Attributes:
        alpha: opacity of the part colours over the video (0..1).
        outline: draw part outlines (silhouette and part borders).
        text_scale: size of the frame/status text (OpenCV font scale; 0 = by image size).
        camera_names: write each camera's name in its view.
    """

    alpha: float = 0.45
    outline: bool = True
    text_scale: float = 0.0
    camera_names: bool = True


def part_colors(n: int) -> np.ndarray:
    """(n, 3) uint8 BGR colours, distinct and bright (golden-ratio hue steps)."""
    import cv2

    hues = (np.arange(n) * 0.618033988749895 * 180.0) % 180.0
    hsv = np.stack([hues, np.full(n, 200.0), np.full(n, 255.0)], axis=1).astype(np.uint8)
    return cv2.cvtColor(hsv[None], cv2.COLOR_HSV2BGR)[0]


def _render_camera(cam):
    """The pinhole camera to render for ``cam`` and the raw -> render pixel maps.

    Returns ``(render_cam, maps)``: ``maps`` is None without distortion, else
    ``(map_x, map_y)`` float32 (H, W): for each raw pixel, its position in the
    (padded, undistorted) render image.
    """
    import cv2

    if not cam.has_distortion:
        return cam, None
    w, h = cam.size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = np.stack([u.ravel(), v.ravel()], axis=1)[:, None, :]
    K = np.asarray(cam.K, np.float64)
    und = cv2.undistortPoints(pts, K, np.asarray(cam.dist, np.float64), P=K)[:, 0, :]
    und = und.reshape(h, w, 2)
    finite = np.isfinite(und).all(axis=2)
    ux, uy = und[..., 0][finite], und[..., 1][finite]
    px = int(min(math.ceil(max(0.0, -ux.min(), ux.max() - (w - 1))), MAX_DISTORTION_PAD * w))
    py = int(min(math.ceil(max(0.0, -uy.min(), uy.max() - (h - 1))), MAX_DISTORTION_PAD * h))
    K2 = K.copy()
    K2[0, 2] += px
    K2[1, 2] += py
    rcam = cam.replace(size=(w + 2 * px, h + 2 * py), K=K2, dist=np.zeros(5))
    map_x = np.where(finite, und[..., 0] + px, -1.0).astype(np.float32)
    map_y = np.where(finite, und[..., 1] + py, -1.0).astype(np.float32)
    return rcam, (map_x, map_y)


class Overlay:
    """Draws ``body`` in a pose over the views of ``cameras``.

    Args:
        body: the body model.
        cameras: the cameras of the views (rig order), with their distortion.
        style: :class:`OverlayStyle`.
        backend: renderer backend (see :class:`~mvtrack.render.Renderer`).
    """

    def __init__(self, body, cameras: Sequence, style: OverlayStyle = OverlayStyle(), backend: str = "auto"):
        from .render import Renderer

        self.body = body
        self.cameras = tuple(cameras)
        self.style = style
        rendered = [_render_camera(c) for c in self.cameras]
        self._maps = [m for _, m in rendered]
        self.renderer = Renderer(body, [rc for rc, _ in rendered], backend=backend)
        self.colors = part_colors(len(body.parts))
        # lookup: label -> colour (0 = background, unused)
        self._lut = np.zeros((256, 3), np.uint8)
        self._lut[1:len(body.parts) + 1] = self.colors

    def labels(self, T_world_part: np.ndarray, cam_index: int) -> np.ndarray:
        """(H, W) uint8 part labels in the raw (distorted) pixels of camera ``cam_index``."""
        import cv2

        lab, _ = self.renderer.render(T_world_part, cam_index)
        maps = self._maps[cam_index]
        if maps is None:
            return lab
        return cv2.remap(lab, maps[0], maps[1], cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=0)

    def draw_view(self, view: np.ndarray, labels: np.ndarray) -> np.ndarray:
        """One view (H, W, 3) uint8 BGR with the part regions of ``labels`` drawn on it (a copy)."""
        view = np.asarray(view)
        if view.ndim != 3 or view.shape[2] != 3 or view.dtype != np.uint8 or view.shape[:2] != labels.shape:
            raise ValueError(f"view: expected {labels.shape + (3,)} uint8, got {view.shape} {view.dtype}")
        out = view.copy()
        mask = labels > 0
        if mask.any():
            a = float(self.style.alpha)
            col = self._lut[labels[mask]].astype(np.float32)
            out[mask] = np.clip(np.rint(view[mask].astype(np.float32) * (1 - a) + col * a), 0, 255).astype(np.uint8)
            if self.style.outline:
                edge = outline_mask(labels)
                out[edge] = self._lut[labels[edge]]
        return out

    def draw(self, views: Sequence[np.ndarray], T_world_part: np.ndarray | None) -> list[np.ndarray]:
        """All views with the model in pose ``T_world_part`` (None: the views unchanged)."""
        if len(views) != len(self.cameras):
            raise ValueError(f"views: expected {len(self.cameras)}, got {len(views)}")
        if T_world_part is None:
            return [np.array(v, copy=True) for v in views]
        return [self.draw_view(v, self.labels(T_world_part, i)) for i, v in enumerate(views)]


def outline_mask(labels: np.ndarray) -> np.ndarray:
    """(H, W) bool: model pixels whose label differs from a 4-neighbour's (silhouette and part borders)."""
    lab = labels
    edge = np.zeros(lab.shape, bool)
    d = lab[1:, :] != lab[:-1, :]
    edge[1:, :] |= d
    edge[:-1, :] |= d
    d = lab[:, 1:] != lab[:, :-1]
    edge[:, 1:] |= d
    edge[:, :-1] |= d
    return edge & (lab > 0)


# ---- composition --------------------------------------------------------------------------------
def mosaic_layout(rig) -> tuple[list[tuple[int, int]], tuple[int, int], tuple[int, int]]:
    """Cell (row, col) of each rig camera, the grid (rows, cols) and the cell size (w, h).

    Quad rigs keep their tile arrangement; separate rigs go in a grid in camera order.
    """
    cams = rig.cameras
    cw = max(c.width for c in cams)
    ch = max(c.height for c in cams)
    if rig.layout.kind == "quad":
        tiles = list(rig.layout.tiles)
        cells = [(tiles.index(c.name) // 2, tiles.index(c.name) % 2) for c in cams]
        return cells, (2, 2), (cw, ch)
    n = len(cams)
    cols = int(math.ceil(math.sqrt(n)))
    rows = int(math.ceil(n / cols))
    return [(k // cols, k % cols) for k in range(n)], (rows, cols), (cw, ch)


def mosaic_size(rig) -> tuple[int, int]:
    """(W, H) of the composed frame, rounded up to even (video encoders need it)."""
    _, (rows, cols), (cw, ch) = mosaic_layout(rig)
    W, H = cols * cw, rows * ch
    return W + W % 2, H + H % 2


def _font_scale(style: OverlayStyle, h: int) -> float:
    return style.text_scale if style.text_scale > 0 else max(0.35, h / 600.0)


def _put_text(img, text, org, scale, color) -> None:
    """Text on a dark box (readable on any video)."""
    import cv2

    th = max(1, int(round(scale * 1.5)))
    (tw, tht), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, th)
    x, y = org
    x0, y0 = max(0, x - 2), max(0, y - tht - 3)
    x1, y1 = min(img.shape[1], x + tw + 2), min(img.shape[0], y + base + 1)
    img[y0:y1, x0:x1] = (img[y0:y1, x0:x1].astype(np.uint16) // 4).astype(np.uint8)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, color, th, cv2.LINE_AA)


def compose(rig, views: Sequence[np.ndarray], frame: int, status: str,
            style: OverlayStyle = OverlayStyle()) -> np.ndarray:
    """Put the views together (see :func:`mosaic_layout`) and write the frame number and status."""
    import cv2

    cells, _, (cw, ch) = mosaic_layout(rig)
    W, H = mosaic_size(rig)
    out = np.zeros((H, W, 3), np.uint8)
    scale = _font_scale(style, ch)
    for (r, c), v, cam in zip(cells, views, rig.cameras):
        h, w = v.shape[:2]
        out[r * ch:r * ch + h, c * cw:c * cw + w] = v
        if style.camera_names:
            _put_text(out, cam.name, (c * cw + 4, r * ch + h - 6), scale * 0.8, (255, 255, 255))
    ok = status == "ok"
    color = (80, 220, 80) if ok else (60, 60, 255)
    (_, tht), _ = cv2.getTextSize("Ag", cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    _put_text(out, f"frame {frame}  {status}", (6, 6 + tht), scale, color)
    return out


# ---- whole videos ------------------------------------------------------------------------------------
def overlay_video(rig, body, video_paths, poses: Iterable[PoseFrame], output: str | None = None,
                  png_dir: str | None = None, every: int = 1, codec: str | None = None,
                  style: OverlayStyle = OverlayStyle(), backend: str = "auto", max_frames: int | None = None,
                  source: str = "poses", progress: Callable[[int], None] | None = None) -> int:
    """Draw ``poses`` over the rig's video; write an overlay video and/or PNG frames.

    The video is read from the first pose's frame to the last pose's frame; a
    frame without a pose is written with status ``no pose``. Every ``every``-th
    frame (counted from the first) also goes to ``png_dir`` as
    ``overlay_<frame>.png``. Returns the number of frames drawn.
    """
    from .rig import Layout, Rig
    from .camera import Camera
    from .video import VideoSink, open_video

    if output is None and png_dir is None:
        raise ValueError("give an output video, a PNG folder, or both")
    if every < 1:
        raise ValueError(f"every: expected a positive integer, got {every}")
    poses = iter(poses)
    pending = next(poses, None)
    if pending is None:
        raise InputError(f"{source}: no poses to draw")
    ov = Overlay(body, rig.cameras, style=style, backend=backend)
    src = open_video(rig, video_paths, start=pending.frame, max_frames=max_frames)
    sink = None
    n = 0
    try:
        if output is not None:
            W, H = mosaic_size(rig)
            out_rig = Rig(fps=rig.fps, layout=Layout("separate"), cameras=(Camera("overlay", size=(W, H)),))
            ext = os.path.splitext(output)[1].lower()
            sink = VideoSink(out_rig, [output], codec=codec or CODEC_BY_EXT.get(ext, "mp4v"), fps=src.fps)
        if png_dir is not None:
            ensure_parent(os.path.join(png_dir, "x"))
        for i, views in src.frames():
            while pending is not None and pending.frame < i:
                pending = next(poses, None)
            if pending is None:
                break
            if pending.frame == i:
                T, status = pending.T_array(body, source), pending.status
                pending = next(poses, None)
            else:
                T, status = None, "no pose"
            img = compose(rig, ov.draw(views, T), i, status, style)
            if sink is not None:
                sink.write([img])
            if png_dir is not None and n % every == 0:
                write_png(os.path.join(png_dir, f"overlay_{i:06d}.png"), img)
            n += 1
            if progress is not None:
                progress(1)
            if pending is None:
                break
        if pending is not None and (max_frames is None or n < max_frames):
            log.warning("%s: poses from frame %d on are past the end of the video", source, pending.frame)
        if sink is not None:
            sink.close()
    except BaseException:
        if sink is not None:
            sink.abort()
        raise
    finally:
        src.close()
    return n


def write_png(path: str, img: np.ndarray) -> None:
    """Write a PNG atomically; OutputError if it cannot be written."""
    import cv2

    tmp = atomic_tmp_path(path, suffix=".png")
    try:
        if not cv2.imwrite(tmp, img):
            raise OutputError(f"{path}: cannot write PNG")
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    commit_tmp(tmp, path)
