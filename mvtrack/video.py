"""Streaming video I/O for a rig (OpenCV): quad-split videos and one video per camera.

Reading (:func:`open_video`) yields, per frame, one view ``(H, W, 3)`` uint8
BGR per camera **in rig camera order** (``rig.cameras``), whatever the tile
order of a quad video. Only one frame per file is held in memory at a time.

- ``layout.kind: quad``: one video; a frame of ``W x H`` holds 2x2 tiles of
  ``W/2 x H/2`` in ``rig.layout.tiles`` order (top-left, top-right,
  bottom-left, bottom-right; ``None`` is an unused tile). Tile pixels are the
  camera's pixels (intrinsics in tile pixels).
- ``layout.kind: separate``: one video per camera, in rig camera order.

A *folder* given instead of a video file is read as one: its images
(:data:`IMAGE_EXTENSIONS`; calibration photos, exported frames) in the natural
order of their names are its frames (PNG, BMP, TIFF: lossless; JPEG: lossy);
the frame rate is the rig's. Separate folders are synchronised by position:
the k-th image of every camera's folder is frame k.

A frame whose size does not match the rig, an odd quad size, a file that
cannot be opened, an empty video and a video that ends before the frame count
its header declares (or before another camera's video) are
:class:`~mvtrack.errors.VideoError` s naming the file and the last readable
frame; nothing is resized or padded.

Writing (:class:`VideoSink`) composes quad frames (or writes one file per
camera) into temporary files beside the targets, renamed on
:meth:`VideoSink.close` and removed on error. The default codec is lossless
FFV1 (use an ``.avi`` or ``.mkv`` name).
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
from typing import Iterator, Sequence

import numpy as np

from .errors import VideoError
from .fileio import atomic_tmp_path, commit_tmp

log = logging.getLogger(__name__)

# FFmpeg's own decoder chatter ("Slice pointer chain broken") would go to
# stderr for every damaged frame; mvtrack reports damage as a VideoError
# instead. AV_LOG_FATAL (8); a user can still override it in the environment.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "8")

#: Codec names accepted by :class:`VideoSink` -> FourCC. Any other 4-character
#: string is passed to OpenCV as a FourCC as is.
CODECS = {
    "ffv1": "FFV1",   # lossless (FFmpeg FFV1), .avi / .mkv
    "hfyu": "HFYU",   # lossless (HuffYUV), .avi
    "mpng": "MPNG",   # lossless (PNG per frame), .avi
    "mjpg": "MJPG",   # lossy, intra only, .avi
    "mp4v": "mp4v",   # lossy MPEG-4 part 2, .mp4
    "xvid": "XVID",
    "avc1": "avc1",   # H.264 where OpenCV's FFmpeg has an encoder
}
#: Codecs that reproduce BGR uint8 frames bit-exactly.
LOSSLESS_CODECS = ("ffv1", "hfyu", "mpng")
#: FourCCs of lossless video as containers give them (case-insensitive): FFV1, HuffYUV, PNG per
#: frame, Ut Video, MagicYUV, uncompressed RGB or grey. Anything else is taken as lossy
#: (:attr:`VideoSource.lossless`), and so is any of these whose decoded pixel format has a subsampled
#: chroma (:data:`SUBSAMPLED_PIXEL_FORMATS`).
LOSSLESS_FOURCCS = ("ffv1", "hfyu", "ffvh", "mpng", "png", "png ", "rgba", "bgra", "bgr", "rgb", "raw",
                    "y800", "dib", "ulrg", "ulra", "uly0", "uly2", "uly4", "ulh0", "ulh2", "ulh4", "uqrg",
                    "uqra", "uqy2", "magy", "m8rg", "m8ra", "m8y0", "m8y2", "m8y4", "m8g0")
#: FourCCs of lossy video whose every frame is coded on its own (motion JPEG, ProRes, DNxHD, CineForm,
#: JPEG 2000, uncompressed YUV with a subsampled chroma; image files): a static background's artefacts
#: repeat from frame to frame. Any other lossy FourCC is taken as coded with inter-frame prediction
#: (H.264, H.265, MPEG-4 part 2, VP9, AV1, ...; :attr:`VideoSource.intra_only`).
INTRA_FOURCCS = ("mjpg", "mjpa", "mjpb", "jpeg", "avrn", "ljpg", "dmb1", "apch", "apcn", "apcs", "apco",
                 "ap4h", "ap4x", "avdn", "avdh", "cfhd", "mjp2", "mj2c", "i420", "iyuv", "yv12", "nv12",
                 "yuy2", "yuyv", "uyvy", "2vuy", "hdyc", "v210")
#: Decoded pixel formats (OpenCV's ``CAP_PROP_CODEC_PIXEL_FORMAT``: FFmpeg's raw-video tags, lower
#: case) whose chroma has less resolution than the image (4:2:0, 4:2:2, 4:1:1, 4:1:0, 4:4:0): a lossless
#: codec's frames then differ from the recorded colours at every colour edge (a harness recording's
#: RGB FFV1 transcoded to FFV1 of 4:2:0 frames: 2.8 grey levels mean absolute difference from the
#: recorded frames; to motion JPEG at ffmpeg's ``-q:v 3``: 2.7), so the video is not lossless. The high-bit-depth tags (``Y3``/``Y4`` followed by 11 for 4:2:0 or 10 for
#: 4:2:2, and the big-endian mirror) are recognised by :func:`chroma_subsampled` itself.
SUBSAMPLED_PIXEL_FORMATS = ("i420", "iyuv", "yv12", "nv12", "nv21", "j420", "y42b", "y41b", "y41p", "yuy2",
                            "yuyv", "uyvy", "yvyu", "y422", "hdyc", "2vuy", "yuv9", "yvu9", "440p")


def chroma_subsampled(tag: int) -> bool:
    """Whether OpenCV's ``CAP_PROP_CODEC_PIXEL_FORMAT`` value ``tag`` names a pixel format with a
    subsampled chroma (:data:`SUBSAMPLED_PIXEL_FORMATS`); False when unknown (0, negative, or not four
    bytes)."""
    if tag <= 0 or tag >= 1 << 32:
        return False
    b = int(tag).to_bytes(4, "little")
    if b[:2] in (b"Y3", b"Y4") and b[2] in (10, 11):
        return True
    if b[2:] in (b"3Y", b"4Y") and b[1] in (10, 11):
        return True
    return b.decode("latin-1").lower() in SUBSAMPLED_PIXEL_FORMATS


DEFAULT_CODEC = "ffv1"
#: Relative fps difference between a video and its rig that is logged.
FPS_WARN_REL = 1e-3


def _cv2():
    import cv2

    # OpenCV's own warnings ("can't be used to capture by name") would add lines to the
    # one-line VideoError a user sees
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
    return cv2


def _size_str(w: int, h: int) -> str:
    return f"{w}x{h}"


class _Input:
    """One opened video file (an OpenCV capture) and what its header says."""

    def __init__(self, path: str):
        cv2 = _cv2()
        self.path = path
        if not os.path.exists(path):
            raise VideoError(f"{path}: file not found")
        if os.path.isdir(path):
            raise VideoError(f"{path}: is a folder, not a video file")
        if os.path.getsize(path) == 0:
            raise VideoError(f"{path}: video is empty (0 bytes)")
        cap = cv2.VideoCapture(path, cv2.CAP_FFMPEG)
        if not cap.isOpened():
            cap.release()
            raise VideoError(f"{path}: cannot open as a video (unknown format or codec, or damaged)")
        self.cap = cap
        self.width = int(round(cap.get(cv2.CAP_PROP_FRAME_WIDTH)))
        self.height = int(round(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        n = cap.get(cv2.CAP_PROP_FRAME_COUNT)
        #: frame count declared by the container, None when unknown
        self.n_frames: int | None = int(round(n)) if np.isfinite(n) and n >= 0 else None
        fps = cap.get(cv2.CAP_PROP_FPS)
        self.fps: float | None = float(fps) if np.isfinite(fps) and fps > 0 else None
        code = int(cap.get(cv2.CAP_PROP_FOURCC)) if np.isfinite(cap.get(cv2.CAP_PROP_FOURCC)) else 0
        #: the codec's FourCC as the container gives it ('' when unknown)
        self.fourcc = "".join(chr((code >> (8 * k)) & 0xFF) for k in range(4)).strip("\0 ") if code > 0 else ""
        pix = cap.get(cv2.CAP_PROP_CODEC_PIXEL_FORMAT)
        #: the decoded frames' chroma has less resolution than the image (:func:`chroma_subsampled`)
        self.subsampled = chroma_subsampled(int(pix)) if np.isfinite(pix) else False
        if self.n_frames == 0:
            self.release()
            raise VideoError(f"{path}: video is empty (no frames)")

    def seek(self, start: int) -> None:
        """Position on frame ``start``: seek, verify the position, else decode forward."""
        if start == 0:
            return
        cv2 = _cv2()
        if self.cap.set(cv2.CAP_PROP_POS_FRAMES, start) and \
                int(round(self.cap.get(cv2.CAP_PROP_POS_FRAMES))) == start:
            return
        # inexact or unsupported seek: reopen and decode up to the start frame
        self.cap.release()
        self.cap = cv2.VideoCapture(self.path, cv2.CAP_FFMPEG)
        for i in range(start):
            if not self.cap.grab():
                raise VideoError(_ended_msg(self.path, i, "before the start frame "
                                            f"{start}"))

    def read(self) -> np.ndarray | None:
        ok, frame = self.cap.read()
        return frame if ok and frame is not None else None

    def grab(self) -> bool:
        """Decode the next frame without converting it to BGR (a frame passed over)."""
        return bool(self.cap.grab())

    def release(self) -> None:
        cap = getattr(self, "cap", None)
        if cap is not None:
            cap.release()
            self.cap = None


#: Image files a folder given as a video is read from (calibration photos, exported frames), in the
#: natural order of their names (``img2`` before ``img10``); the lossless ones (PNG, BMP, TIFF) make a
#: lossless source.
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
LOSSLESS_IMAGE_EXTENSIONS = (".png", ".bmp", ".tif", ".tiff")


def _natural_key(name: str):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


class _ImageFolder:
    """A folder of images read as a video (the interface of :class:`_Input`): frame k is the k-th
    image file in natural order of the names."""

    def __init__(self, path: str):
        self.path = path
        names = sorted((n for n in os.listdir(path) if os.path.splitext(n)[1].lower() in IMAGE_EXTENSIONS
                        and os.path.isfile(os.path.join(path, n))), key=_natural_key)
        if not names:
            raise VideoError(f"{path}: is a folder without images ({', '.join(IMAGE_EXTENSIONS)}), not a video")
        self.files = [os.path.join(path, n) for n in names]
        first = self._imread(0)
        self.height, self.width = first.shape[:2]
        self.n_frames: int | None = len(self.files)
        self.fps: float | None = None
        lossless = all(os.path.splitext(f)[1].lower() in LOSSLESS_IMAGE_EXTENSIONS for f in self.files)
        self.fourcc = "png" if lossless else "jpeg"
        self.subsampled = False
        self._next = 0

    def _imread(self, k: int) -> np.ndarray:
        cv2 = _cv2()
        img = cv2.imread(self.files[k], cv2.IMREAD_COLOR)
        if img is None:
            raise VideoError(f"{self.files[k]}: cannot read as an image (frame {k} of {self.path})")
        return img

    def seek(self, start: int) -> None:
        self._next = int(start)

    def read(self) -> np.ndarray | None:
        if self.files is None or self._next >= len(self.files):
            return None
        img = self._imread(self._next)
        if (img.shape[1], img.shape[0]) != (self.width, self.height):
            raise VideoError(f"{self.files[self._next]}: image size {_size_str(img.shape[1], img.shape[0])} "
                             f"differs from the folder's first image ({_size_str(self.width, self.height)})")
        self._next += 1
        return img

    def grab(self) -> bool:
        if self.files is None or self._next >= len(self.files):
            return False
        self._next += 1
        return True

    def release(self) -> None:
        self.files = None


def _open_input(path: str):
    """A video file, or a folder of images read as one."""
    if os.path.isdir(path):
        return _ImageFolder(path)
    return _Input(path)


def _ended_msg(path: str, index: int, reason: str) -> str:
    last = f"last readable frame {index - 1}" if index > 0 else "no readable frame"
    return f"{path}: ends early at frame {index}: {last}; {reason}"


class VideoSource:
    """Frames of a rig's video(s), streamed; see :func:`open_video`.

    Iterating yields, per frame, a list of ``(H, W, 3)`` uint8 BGR views in
    rig camera order; :meth:`frames` also yields the frame index.

    Attributes:
        rig: the rig (possibly a subset of cameras).
        paths: the video file(s).
        start: index of the first frame yielded.
        fps: the frame rate declared by the (first) video, else ``rig.fps``.
        total_frames: frames in the file(s) as declared by their headers (None if unknown).
        n_frames: frames this source yields (``total_frames - start``, capped by
            ``max_frames``); None if unknown.
    """

    def __init__(self, rig, paths: str | os.PathLike | Sequence[str | os.PathLike],
                 start: int = 0, max_frames: int | None = None):
        if isinstance(paths, (str, os.PathLike)):
            paths = [paths]
        self.rig = rig
        self.paths = tuple(os.fspath(p) for p in paths)
        if isinstance(start, bool) or int(start) != start or start < 0:
            raise ValueError(f"start: expected a non-negative integer, got {start!r}")
        if max_frames is not None and (int(max_frames) != max_frames or max_frames < 0):
            raise ValueError(f"max_frames: expected a non-negative integer or None, got {max_frames!r}")
        self.start = int(start)
        self.max_frames = None if max_frames is None else int(max_frames)
        kind = rig.layout.kind
        if kind == "quad":
            if len(self.paths) != 1:
                raise VideoError(f"a quad rig takes exactly one video, got {len(self.paths)} "
                                 f"({', '.join(self.paths) or 'none'})")
            self._plan = self._quad_plan()
        elif kind == "separate":
            names = rig.names
            if len(self.paths) != len(names):
                raise VideoError(f"a separate-video rig takes one video per camera "
                                 f"({', '.join(names)}): expected {len(names)} files, got {len(self.paths)}")
            self._plan = None
        else:
            raise VideoError(f"unknown rig layout kind {kind!r}")
        self._inputs: list[_Input] | None = None
        self._consumed = False
        self._open()

    # ---- opening and checks ------------------------------------------------------
    def _quad_plan(self) -> list[tuple[int, int]]:
        """(row, col) of the tile of each rig camera."""
        tiles = list(self.rig.layout.tiles)
        plan = []
        for name in self.rig.names:
            if name not in tiles:
                raise VideoError(f"camera {name} is in no tile of the quad layout {tiles}")
            k = tiles.index(name)
            plan.append((k // 2, k % 2))
        return plan

    def _open(self) -> None:
        inputs: list[_Input] = []
        try:
            for p in self.paths:
                inputs.append(_open_input(p))
            self._check_sizes(inputs)
            self.total_frames = self._check_counts(inputs)
            if self.total_frames is not None and self.start >= self.total_frames:
                raise VideoError(f"{inputs[0].path}: start frame {self.start} is past the end "
                                 f"(the video has {self.total_frames} frames, last frame "
                                 f"{self.total_frames - 1})")
            for inp in inputs:
                inp.seek(self.start)
        except BaseException:
            for inp in inputs:
                inp.release()
            raise
        self._inputs = inputs
        self.fps = inputs[0].fps or float(self.rig.fps)
        if inputs[0].fps and abs(inputs[0].fps - self.rig.fps) > FPS_WARN_REL * self.rig.fps:
            log.warning("%s: video frame rate %.3f differs from the rig's fps %.3f",
                        inputs[0].path, inputs[0].fps, self.rig.fps)
        n = None if self.total_frames is None else self.total_frames - self.start
        if self.max_frames is not None:
            n = self.max_frames if n is None else min(n, self.max_frames)
        self.n_frames = n

    @property
    def lossless(self) -> bool:
        """Whether every file's codec is lossless (:data:`LOSSLESS_FOURCCS`) and its frames' chroma is
        not subsampled (:func:`chroma_subsampled`); an unknown codec counts as lossy."""
        return bool(self._inputs) and all(inp.fourcc.lower() in LOSSLESS_FOURCCS and not inp.subsampled
                                          for inp in self._inputs)

    @property
    def intra_only(self) -> bool:
        """Whether every file codes each frame on its own (lossless, or :data:`INTRA_FOURCCS`: motion
        JPEG, image files); an unknown FourCC counts as inter-frame."""
        return bool(self._inputs) and all(inp.fourcc.lower() in LOSSLESS_FOURCCS + INTRA_FOURCCS
                                          for inp in self._inputs)

    def _expected_size(self, cam_index: int | None) -> tuple[int, int]:
        if cam_index is None:  # quad
            w, h = self.rig.tile_size
            return 2 * w, 2 * h
        return self.rig.cameras[cam_index].size

    def _size_error(self, path: str, w: int, h: int, cam_index: int | None, where: str = "") -> VideoError:
        ew, eh = self._expected_size(cam_index)
        where = f"frame {where}: " if where != "" else ""
        if cam_index is None:
            tw, th = self.rig.tile_size
            if w % 2 or h % 2:
                return VideoError(f"{path}: {where}frame size {_size_str(w, h)} is odd; a quad frame holds "
                                  f"2x2 equal tiles: expected {_size_str(ew, eh)} (tiles of {_size_str(tw, th)})")
            return VideoError(f"{path}: {where}frame size {_size_str(w, h)} does not match the rig: expected "
                              f"{_size_str(ew, eh)} (2x2 tiles of {_size_str(tw, th)})")
        name = self.rig.cameras[cam_index].name
        return VideoError(f"{path}: {where}frame size {_size_str(w, h)} does not match camera {name}: "
                          f"expected {_size_str(ew, eh)}")

    def _check_sizes(self, inputs: list[_Input]) -> None:
        for k, inp in enumerate(inputs):
            ci = None if self._plan is not None else k
            if (inp.width, inp.height) != self._expected_size(ci):
                raise self._size_error(inp.path, inp.width, inp.height, ci)

    def _check_counts(self, inputs: list[_Input]) -> int | None:
        counts = [inp.n_frames for inp in inputs]
        if any(c is None for c in counts):
            return None
        longest = int(np.argmax(counts))
        for inp, c in zip(inputs, counts):
            if c < counts[longest]:
                raise VideoError(_ended_msg(inp.path, c, f"{inputs[longest].path} has "
                                            f"{counts[longest]} frames"))
        return counts[0]

    # ---- iteration -----------------------------------------------------------------
    def frames(self) -> Iterator[tuple[int, list[np.ndarray]]]:
        """Yield ``(frame index, views)``; views in rig camera order."""
        if self._consumed or self._inputs is None:
            self.close()
            self._open()
        self._consumed = True
        i = self.start
        count = 0
        try:
            while self.max_frames is None or count < self.max_frames:
                views = self._read_views(i)
                if views is None:
                    return
                yield i, views
                i += 1
                count += 1
        finally:
            self.close()

    def _read_views(self, i: int) -> list[np.ndarray] | None:
        """The views of the next frame (index ``i``), None at the end of the video(s)."""
        inputs = self._inputs
        raw = [inp.read() for inp in inputs]
        got = [r is not None for r in raw]
        if not any(got):
            if self.total_frames is not None and i < self.total_frames:
                raise VideoError(_ended_msg(inputs[0].path, i, f"the file header says "
                                            f"{self.total_frames} frames"))
            if i == self.start:
                raise VideoError(f"{inputs[0].path}: video is empty (no readable frame"
                                 f"{'' if i == 0 else f' from frame {i}'})")
            return None
        if not all(got):
            bad = got.index(False)
            other = inputs[got.index(True)].path
            raise VideoError(_ended_msg(inputs[bad].path, i, f"{other} has frame {i}"))
        return self._views(raw, i)

    def __iter__(self) -> Iterator[list[np.ndarray]]:
        for _, views in self.frames():
            yield views

    def __len__(self) -> int:
        if self.n_frames is None:
            raise TypeError("the number of frames of this video is unknown")
        return self.n_frames

    def _views(self, raw: list[np.ndarray], index: int) -> list[np.ndarray]:
        if self._plan is None:
            for k, (inp, f) in enumerate(zip(self._inputs, raw)):
                if (f.shape[1], f.shape[0]) != self._expected_size(k):
                    raise self._size_error(inp.path, f.shape[1], f.shape[0], k, where=index)
            return [_bgr(f) for f in raw]
        f = raw[0]
        H, W = f.shape[:2]
        if (W, H) != self._expected_size(None):
            raise self._size_error(self._inputs[0].path, W, H, None, where=index)
        f = _bgr(f)
        w, h = self.rig.tile_size
        return [np.ascontiguousarray(f[r * h:(r + 1) * h, c * w:(c + 1) * w]) for r, c in self._plan]

    def close(self) -> None:
        if self._inputs is not None:
            for inp in self._inputs:
                inp.release()
            self._inputs = None

    def __enter__(self) -> "VideoSource":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        with contextlib.suppress(Exception):
            self.close()


def _bgr(f: np.ndarray) -> np.ndarray:
    if f.ndim == 2:
        return np.repeat(f[:, :, None], 3, axis=2)
    if f.shape[2] == 4:
        return np.ascontiguousarray(f[:, :, :3])
    return f


#: Frames :func:`read_frames_at` decodes forward on one capture to reach the next frame asked for,
#: rather than a seek: OpenCV's seek decodes from the key frame before ``frame - 16`` (17 to 28
#: frames of OpenCV's FFV1 with key frames every 12), after opening the file again.
FORWARD_MAX_GAP = 32


def read_frames_at(rig, paths: str | os.PathLike | Sequence[str | os.PathLike], indices: Sequence[int],
                   max_gap: int = FORWARD_MAX_GAP, stop=None) -> list[tuple[int, list[np.ndarray]]]:
    """``(index, views)`` of the frames ``indices`` (increasing), the views those of
    ``open_video(rig, paths, start=i, max_frames=1)`` of each (the frames that one cannot read are
    left out, as a caller skipping that one's :class:`VideoError` would).

    A frame at most ``max_gap`` frames after the last one read is reached by decoding forward on
    the same capture(s) (``grab``, no BGR conversion), any other by that seek; a frame the forward
    decoding cannot read is tried by the seek. ``stop`` (a :class:`threading.Event`): once set, the
    frames read so far are returned.
    """
    out: list[tuple[int, list[np.ndarray]]] = []
    src: VideoSource | None = None
    nxt = -1   # the index of the frame src reads next
    prev = -1
    try:
        for i in indices:
            if stop is not None and stop.is_set():
                break
            i = int(i)
            if i <= prev:
                raise ValueError(f"indices: expected increasing frame indices, got {i} after {prev}")
            prev = i
            views = None
            if src is not None and 0 <= i - nxt <= max_gap:
                try:
                    if all(inp.grab() for _ in range(i - nxt) for inp in src._inputs):
                        views = src._read_views(i)
                except VideoError:
                    views = None
                nxt = i + 1
                if views is None:   # the forward decoding failed: the seek decides
                    src.close()
                    src = None
            if views is None:
                if src is not None:
                    src.close()
                    src = None
                try:
                    src = open_video(rig, paths, start=i)
                    views = src._read_views(i)
                    nxt = i + 1
                except VideoError:
                    views = None
                if views is None and src is not None:
                    src.close()
                    src = None
            if views is not None:
                out.append((i, views))
    finally:
        if src is not None:
            src.close()
    return out


def open_video(rig, paths: str | os.PathLike | Sequence[str | os.PathLike], start: int = 0,
               max_frames: int | None = None) -> VideoSource:
    """Open a rig's video(s) for streaming.

    Args:
        rig: the :class:`~mvtrack.rig.Rig` (or a ``rig.subset(names)``: only
            those cameras' views are returned).
        paths: one quad video for ``layout.kind: quad``; one video per camera of
            ``rig.cameras`` (same order) for ``separate``.
        start: first frame to yield (seek; the position is verified).
        max_frames: yield at most this many frames.

    Returns:
        A :class:`VideoSource`; iterate it for lists of views in rig camera order.

    Raises:
        VideoError: missing/unreadable/empty file, frame size not matching the
            rig (or odd for a quad), separate videos of different lengths,
            ``start`` past the end. Damage found while streaming (a file that
            ends before its declared length or before another camera's video)
            is raised from the iteration, naming the last readable frame.
    """
    return VideoSource(rig, paths, start=start, max_frames=max_frames)


def fourcc_of(codec: str) -> str:
    """The FourCC of a codec name (``ffv1``, ``mjpg``, ... or any 4-character FourCC)."""
    c = CODECS.get(codec.lower())
    if c is None:
        if len(codec) != 4:
            raise VideoError(f"unknown codec {codec!r}: use one of {', '.join(CODECS)} or a 4-character FourCC")
        c = codec
    return c


class VideoSink:
    """Write a rig's views as a quad video or one video per camera (atomically).

    ``write(views)`` takes one ``(h, w, 3)`` (or ``(h, w)`` grey) uint8 view per
    camera of ``rig.cameras`` in that order. Quad tiles of cameras not in the
    rig (a subset) and ``None`` tiles are black. Files are written beside the
    targets under temporary names and renamed on :meth:`close`; used as a
    context manager, an exception removes them instead.
    """

    def __init__(self, rig, paths: str | os.PathLike | Sequence[str | os.PathLike],
                 codec: str = DEFAULT_CODEC, fps: float | None = None):
        cv2 = _cv2()
        if isinstance(paths, (str, os.PathLike)):
            paths = [paths]
        self.rig = rig
        self.paths = tuple(os.fspath(p) for p in paths)
        self.codec = codec
        self.fps = float(rig.fps if fps is None else fps)
        if not self.fps > 0:
            raise ValueError(f"fps: expected a positive number, got {self.fps}")
        self.n_written = 0
        kind = rig.layout.kind
        if kind == "quad":
            if len(self.paths) != 1:
                raise VideoError(f"a quad rig writes exactly one video, got {len(self.paths)} paths")
            tiles = list(rig.layout.tiles)
            for n in rig.names:
                if n not in tiles:
                    raise VideoError(f"camera {n} is in no tile of the quad layout {tiles}")
            self._plan = [(tiles.index(n) // 2, tiles.index(n) % 2) for n in rig.names]
            w, h = rig.tile_size
            sizes = [(2 * w, 2 * h)]
        elif kind == "separate":
            if len(self.paths) != len(rig.cameras):
                raise VideoError(f"a separate-video rig writes one video per camera "
                                 f"({', '.join(rig.names)}): expected {len(rig.cameras)} paths, "
                                 f"got {len(self.paths)}")
            self._plan = None
            sizes = [c.size for c in rig.cameras]
        else:
            raise VideoError(f"unknown rig layout kind {kind!r}")
        for path, (w, h) in zip(self.paths, sizes):
            if w % 2 or h % 2:
                raise VideoError(f"{path}: cannot write frames of odd size {_size_str(w, h)} "
                                 f"(OpenCV's FFmpeg writer would crop them to even)")
        fourcc = cv2.VideoWriter_fourcc(*fourcc_of(codec))
        self._tmps: list[str] = []
        self._writers = []
        try:
            for path, size in zip(self.paths, sizes):
                tmp = atomic_tmp_path(path)
                self._tmps.append(tmp)
                wr = cv2.VideoWriter(tmp, cv2.CAP_FFMPEG, fourcc, self.fps, size, True)
                if not wr.isOpened():
                    wr.release()
                    raise VideoError(f"{path}: cannot write a video with codec {codec!r} "
                                     f"({os.path.splitext(path)[1] or 'no extension'}); try "
                                     f"ffv1 in .avi (lossless) or mp4v in .mp4")
                self._writers.append(wr)
        except BaseException:
            self.abort()
            raise

    @property
    def lossless(self) -> bool:
        return self.codec.lower() in LOSSLESS_CODECS

    def _check(self, views: Sequence[np.ndarray]) -> list[np.ndarray]:
        cams = self.rig.cameras
        if len(views) != len(cams):
            raise ValueError(f"views: expected {len(cams)} (one per camera {', '.join(self.rig.names)}), "
                             f"got {len(views)}")
        out = []
        for k, (v, cam) in enumerate(zip(views, cams)):
            v = np.asarray(v)
            w, h = cam.size
            if v.dtype != np.uint8 or not (v.shape == (h, w, 3) or v.shape == (h, w)):
                raise ValueError(f"views[{k}] ({cam.name}): expected ({h}, {w}, 3) uint8, "
                                 f"got {v.shape} {v.dtype}")
            out.append(_bgr(v))
        return out

    def write(self, views: Sequence[np.ndarray]) -> None:
        """Write one frame: ``views`` in rig camera order."""
        if not self._writers:
            raise VideoError(f"{self.paths[0]}: video already closed")
        views = self._check(views)
        if self._plan is None:
            for wr, v in zip(self._writers, views):
                wr.write(np.ascontiguousarray(v))
        else:
            w, h = self.rig.tile_size
            frame = np.zeros((2 * h, 2 * w, 3), np.uint8)
            for (r, c), v in zip(self._plan, views):
                frame[r * h:(r + 1) * h, c * w:(c + 1) * w] = v
            self._writers[0].write(frame)
        self.n_written += 1

    def close(self) -> None:
        """Finish the files and rename them over the targets."""
        if not self._writers:
            return
        for wr in self._writers:
            wr.release()
        self._writers = []
        try:
            for tmp, path in zip(self._tmps, self.paths):
                if not os.path.exists(tmp) or os.path.getsize(tmp) == 0:
                    raise VideoError(f"{path}: the video writer produced no file")
            for tmp, path in zip(self._tmps, self.paths):
                commit_tmp(tmp, path)
        except BaseException:
            self.abort()
            raise
        self._tmps = []

    def abort(self) -> None:
        """Drop the temporary files; the targets are left untouched."""
        for wr in self._writers:
            with contextlib.suppress(Exception):
                wr.release()
        self._writers = []
        for tmp in self._tmps:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
        self._tmps = []

    def __enter__(self) -> "VideoSink":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
