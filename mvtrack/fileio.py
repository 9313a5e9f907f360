"""Safe writing of output files: atomically (temporary file, then rename)."""

from __future__ import annotations

import contextlib
import os
import tempfile
from typing import IO, Iterator

from .errors import OutputError


def ensure_parent(path: str | os.PathLike) -> None:
    """Create the parent folder of ``path``; OutputError if impossible."""
    parent = os.path.dirname(os.path.abspath(os.fspath(path)))
    try:
        os.makedirs(parent, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{parent}: cannot create output folder: {exc.strerror}") from None


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w") -> Iterator[IO]:
    """Open a temporary file beside ``path``; on success rename it over ``path``.

    On any exception the temporary file is removed and ``path`` is untouched,
    so a crash never leaves a half-written output.
    """
    path = os.fspath(path)
    ensure_parent(path)
    folder = os.path.dirname(os.path.abspath(path))
    try:
        fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp", dir=folder)
    except OSError as exc:
        raise OutputError(f"{path}: cannot write: {exc.strerror}") from None
    try:
        kwargs = {} if "b" in mode else {"encoding": "utf-8", "newline": "\n"}
        with os.fdopen(fd, mode, **kwargs) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    with atomic_open(path, "w") as fh:
        fh.write(text)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_open(path, "wb") as fh:
        fh.write(data)


def atomic_tmp_path(path: str | os.PathLike, suffix: str = "") -> str:
    """A temporary path beside ``path`` (same folder, so rename is atomic).

    For writers that need a file name (OpenCV's VideoWriter, cv2.imwrite);
    pair with :func:`commit_tmp` or remove on failure.
    """
    path = os.fspath(path)
    ensure_parent(path)
    folder = os.path.dirname(os.path.abspath(path))
    base, ext = os.path.splitext(os.path.basename(path))
    try:
        fd, tmp = tempfile.mkstemp(prefix="." + base + ".", suffix=".tmp" + (suffix or ext), dir=folder)
    except OSError as exc:
        raise OutputError(f"{path}: cannot write: {exc.strerror}") from None
    os.close(fd)
    return tmp


def commit_tmp(tmp: str, path: str | os.PathLike) -> None:
    try:
        os.replace(tmp, os.fspath(path))
    except OSError as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise OutputError(f"{path}: cannot write: {exc.strerror}") from None
