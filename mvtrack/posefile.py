"""Pose files (``*.jsonl``, CONVENTIONS.md section 4): streaming read and write.

One JSON object per line: ``frame``, ``time``, ``status`` and ``parts`` (every
part's ``R_world_part`` and ``t_world_part``); further keys are kept in
``extra`` and written back. A file whose last line is cut short is read up to
the last complete line and the cut is *reported* (``PoseReader.partial``, a
logged warning, or an error with ``strict=True``), never silently dropped.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import math
import os
import stat
import sys
from dataclasses import dataclass, field
from typing import IO, Iterator

import numpy as np

from .errors import MvtrackError, OutputError, PoseFileError
from .fileio import atomic_open, ensure_parent
from .rotations import make_T
from .schema import ROTATION_TOL

log = logging.getLogger(__name__)

STATUS_OK = "ok"
RESERVED_KEYS = ("frame", "time", "status", "parts")


@dataclass
class PoseFrame:
    """One line of a pose file.

    ``parts`` maps part name -> (4, 4) ``T_world_part``.
    """

    frame: int
    time: float
    status: str
    parts: dict[str, np.ndarray]
    extra: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status == STATUS_OK

    def T_array(self, body, source: str = "pose") -> np.ndarray:
        """(P, 4, 4) transforms in body order; PoseFileError if a part is missing."""
        out = np.empty((len(body.parts), 4, 4))
        for j, name in enumerate(body.names):
            if name not in self.parts:
                raise PoseFileError(f"{source}: frame {self.frame}: part {name!r} missing "
                                    f"(the body has {', '.join(body.names)})")
            out[j] = self.parts[name]
        return out

    @staticmethod
    def from_T(frame: int, time: float, status: str, body, T_world_part: np.ndarray,
               extra: dict | None = None) -> "PoseFrame":
        return PoseFrame(frame, time, status,
                         {n: T_world_part[j].copy() for j, n in enumerate(body.names)}, dict(extra or {}))

    def to_json(self) -> str:
        parts = {}
        for name, T in self.parts.items():
            parts[name] = {"R_world_part": np.round(T[:3, :3], 10).tolist(),
                           "t_world_part": np.round(T[:3, 3], 10).tolist()}
        obj = {"frame": int(self.frame), "time": float(self.time), "status": self.status, "parts": parts}
        for k, v in self.extra.items():
            if k not in RESERVED_KEYS:
                obj[k] = v
        return json.dumps(obj, separators=(",", ":"), allow_nan=False, default=_json_default)


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, (np.integer,)):
        return int(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _bad(source: str, lineno: int, msg: str) -> PoseFileError:
    return PoseFileError(f"{source}: line {lineno}: {msg}")


def _matrix(v, shape, source, lineno, where) -> np.ndarray:
    try:
        a = np.array(v, dtype=float)
    except (TypeError, ValueError):
        raise _bad(source, lineno, f"{where}: expected {'x'.join(map(str, shape))} numbers") from None
    if a.shape != shape or isinstance(v, str):
        raise _bad(source, lineno, f"{where}: expected {'x'.join(map(str, shape))}, got "
                                   f"{'x'.join(map(str, a.shape)) or type(v).__name__}")
    if not np.all(np.isfinite(a)):
        raise _bad(source, lineno, f"{where}: NaN or inf")
    return a


def parse_pose_line(line: str, source: str = "pose", lineno: int = 1) -> PoseFrame:
    """Parse and validate one JSON line."""
    try:
        obj = json.loads(line, parse_constant=lambda c: float(c))
    except json.JSONDecodeError as exc:
        raise _bad(source, lineno, f"not valid JSON ({exc.msg})") from None
    if not isinstance(obj, dict):
        raise _bad(source, lineno, "expected a JSON object")
    for key in ("frame", "parts"):
        if key not in obj:
            raise _bad(source, lineno, f"missing key {key!r}")
    frame = obj["frame"]
    if isinstance(frame, bool) or not isinstance(frame, int) or frame < 0:
        raise _bad(source, lineno, f"frame: expected a non-negative integer, got {frame!r}")
    time = obj.get("time", 0.0)
    if isinstance(time, bool) or not isinstance(time, (int, float)) or not math.isfinite(time):
        raise _bad(source, lineno, f"time: expected a finite number, got {time!r}")
    status = obj.get("status", STATUS_OK)
    if not isinstance(status, str) or not status:
        raise _bad(source, lineno, f"status: expected a word, got {status!r}")
    parts_obj = obj["parts"]
    if not isinstance(parts_obj, dict) or not parts_obj:
        raise _bad(source, lineno, "parts: expected a non-empty mapping")
    parts = {}
    for name, p in parts_obj.items():
        if not isinstance(p, dict) or "R_world_part" not in p or "t_world_part" not in p:
            raise _bad(source, lineno, f"parts.{name}: expected R_world_part and t_world_part")
        R = _matrix(p["R_world_part"], (3, 3), source, lineno, f"parts.{name}.R_world_part")
        t = _matrix(p["t_world_part"], (3,), source, lineno, f"parts.{name}.t_world_part")
        err = np.abs(R.T @ R - np.eye(3)).max()
        if err > ROTATION_TOL or np.linalg.det(R) < 0:
            raise _bad(source, lineno, f"parts.{name}.R_world_part: not a rotation matrix")
        from .rotations import orthonormalize

        parts[name] = make_T(orthonormalize(R), t)
    extra = {k: v for k, v in obj.items() if k not in RESERVED_KEYS}
    return PoseFrame(int(frame), float(time), status, parts, extra)


class PoseReader:
    """Iterate over the frames of a pose file (path, ``-`` for stdin, or a stream).

    After iteration, ``partial`` holds the text of a cut-off last line (or None).
    """

    def __init__(self, src: str | os.PathLike | IO[str], strict: bool = False):
        self.src = src
        self.strict = strict
        self.partial: str | None = None
        self.count = 0
        if isinstance(src, (str, os.PathLike)):
            self.source = "<stdin>" if os.fspath(src) == "-" else os.fspath(src)
        else:
            self.source = getattr(src, "name", "<stream>")

    def _open(self) -> tuple[IO[str], bool]:
        if not isinstance(self.src, (str, os.PathLike)):
            return self.src, False
        if os.fspath(self.src) == "-":
            return sys.stdin, False
        try:
            return open(self.src, "r", encoding="utf-8"), True
        except FileNotFoundError:
            raise PoseFileError(f"{self.source}: file not found") from None
        except OSError as exc:
            raise PoseFileError(f"{self.source}: cannot read: {exc.strerror}") from None

    def __iter__(self) -> Iterator[PoseFrame]:
        fh, close = self._open()
        try:
            lineno = 0
            for line in fh:
                lineno += 1
                if not line.endswith("\n"):
                    # last line without newline: complete if it parses, else partial
                    try:
                        frame = parse_pose_line(line, self.source, lineno)
                    except PoseFileError:
                        if not line.strip():
                            return
                        self.partial = line
                        msg = (f"{self.source}: line {lineno}: incomplete last line "
                               f"({len(line)} characters, ignored; {self.count} complete frames)")
                        if self.strict:
                            raise PoseFileError(msg) from None
                        log.warning(msg)
                        return
                    self.count += 1
                    yield frame
                    return
                if not line.strip():
                    continue
                frame = parse_pose_line(line, self.source, lineno)
                self.count += 1
                yield frame
        except UnicodeDecodeError:
            raise PoseFileError(f"{self.source}: not a text (JSONL) file") from None
        finally:
            if close:
                fh.close()


def read_poses(src, strict: bool = False) -> list[PoseFrame]:
    """All frames of a pose file (see :class:`PoseReader`)."""
    return list(PoseReader(src, strict=strict))


def read_single_pose(src, frame: int | None = None) -> PoseFrame:
    """The pose of one frame (the first line when ``frame`` is None)."""
    reader = PoseReader(src)
    for f in reader:
        if frame is None or f.frame == frame:
            return f
    what = "no frame" if frame is None else f"no frame {frame}"
    raise PoseFileError(f"{reader.source}: {what} in the file")


class PoseWriter:
    """Stream frames to a JSONL file line by line (flushed), or to stdout (``-``).

    ``append=True`` continues an existing file (for ``--resume``).
    """

    def __init__(self, dst: str | os.PathLike | IO[str], append: bool = False, fsync_every: int = 25):
        self._close = False
        self._sync = False
        self._n = 0
        self._append = bool(append)
        self.fsync_every = fsync_every
        if isinstance(dst, (str, os.PathLike)) and os.fspath(dst) == "-":
            self.fh: IO[str] = sys.stdout
            self.name = "<stdout>"
        elif isinstance(dst, (str, os.PathLike)):
            self.name = os.fspath(dst)
            ensure_parent(self.name)
            try:
                self.fh = open(self.name, "a" if append else "w", encoding="utf-8", newline="\n")
            except OSError as exc:
                raise OutputError(f"{self.name}: cannot write: {exc.strerror}") from None
            self._close = True
            # fsync only files on disk (a device such as /dev/null refuses it)
            self._sync = stat.S_ISREG(os.fstat(self.fh.fileno()).st_mode)
        else:
            self.fh = dst
            self.name = getattr(dst, "name", "<stream>")

    def write(self, frame: PoseFrame) -> None:
        try:
            self.fh.write(frame.to_json() + "\n")
            self.fh.flush()
            self._n += 1
            if self._close and self._sync and self._n % self.fsync_every == 0:
                os.fsync(self.fh.fileno())
        except BrokenPipeError:
            raise
        except OSError as exc:
            raise OutputError(f"{self.name}: cannot write: {exc.strerror}") from None

    def close(self) -> None:
        if self._close and not self.fh.closed:
            try:
                self.fh.flush()
                if self._sync:
                    os.fsync(self.fh.fileno())
            except OSError as exc:
                raise OutputError(f"{self.name}: cannot write: {exc.strerror}") from None
            finally:
                with contextlib.suppress(OSError):
                    self.fh.close()

    def __enter__(self) -> "PoseWriter":
        return self

    def __exit__(self, exc_type, *exc) -> None:
        if exc_type is None:
            self.close()
        else:  # the error in flight is the one to report (a full disk fails the close too)
            with contextlib.suppress(MvtrackError):
                self.close()
            if self._close and self._sync and self._n == 0 and not self._append:
                # an error before the first line (bad input found while setting up): no empty file is left
                with contextlib.suppress(OSError):
                    os.remove(self.name)


def write_poses(frames, path: str | os.PathLike) -> None:
    """Write a whole pose file atomically (``-`` streams to stdout)."""
    if os.fspath(path) == "-":
        w = PoseWriter("-")
        for f in frames:
            w.write(f)
        return
    with atomic_open(path, "w") as fh:
        for f in frames:
            fh.write(f.to_json() + "\n")


def truncate_to_complete(path: str | os.PathLike) -> int:
    """Cut a streamed pose file back to its last complete line; return its frame count.

    Used by ``track --resume`` after a crash left a partial line.
    """
    path = os.fspath(path)
    with open(path, "rb") as fh:
        data = fh.read()
    end = data.rfind(b"\n") + 1
    if end != len(data):
        with open(path, "r+b") as fh:
            fh.truncate(end)
    return sum(1 for line in io.BytesIO(data[:end]) if line.strip())
