"""Safe writing of output files: atomically (temporary file, then rename)."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from typing import IO, Iterator

from .errors import OutputError


def ensure_parent(path: str | os.PathLike) -> None:
    """Create the parent folder of ``path``; OutputError if impossible."""
    parent = os.path.dirname(os.path.abspath(os.fspath(path)))
    try:
        os.makedirs(parent, exist_ok=True)
    except OSError as exc:
        why = exc.strerror
        up = parent
        while up != os.path.dirname(up) and not os.path.lexists(up):
            up = os.path.dirname(up)
        if os.path.lexists(up) and not os.path.isdir(up):  # a file where a folder should be
            why = f"{up} is a file, not a folder"
        raise OutputError(f"{parent}: cannot create output folder: {why}") from None


def output_target(path: str | os.PathLike) -> tuple[str, bool]:
    """Where an output named ``path`` goes: ``(file to replace atomically, False)``, or
    ``(path, True)`` for an existing file that is not a regular file (``/dev/null``, a FIFO),
    which is written in place: renaming a temporary file over it would replace the device.

    A symbolic link to a file is followed (the link stays, its target is replaced).
    OutputError when ``path`` is a folder.
    """
    path = os.fspath(path)
    if os.path.isdir(path):
        raise OutputError(f"{path}: is a folder, expected a file name")
    if os.path.exists(path) and not os.path.isfile(path):
        return path, True
    return (os.path.realpath(path) if os.path.islink(path) else path), False


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w") -> Iterator[IO]:
    """Open a temporary file beside ``path``; on success rename it over ``path``.

    On any exception the temporary file is removed and ``path`` is untouched,
    so a crash never leaves a half-written output. A device or FIFO (see
    :func:`output_target`) is written directly.
    """
    path = os.fspath(path)
    target, in_place = output_target(path)
    kwargs = {} if "b" in mode else {"encoding": "utf-8", "newline": "\n"}
    if in_place:
        try:
            fh = open(path, mode, **kwargs)
        except OSError as exc:
            raise OutputError(f"{path}: cannot write: {exc.strerror}") from None
        try:
            with fh:
                yield fh
        except OSError as exc:  # the close (flush) of a device, e.g. /dev/full
            raise OutputError(f"{path}: cannot write: {exc.strerror}") from None
        return
    ensure_parent(target)
    folder = os.path.dirname(os.path.abspath(target))
    try:
        fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(target) + ".", suffix=".tmp", dir=folder)
    except OSError as exc:
        raise OutputError(f"{path}: cannot write: {exc.strerror}") from None
    try:
        with os.fdopen(fd, mode, **kwargs) as fh:
            yield fh
            try:
                fh.flush()
                os.fsync(fh.fileno())
            except OSError as exc:
                raise OutputError(f"{path}: cannot write: {exc.strerror}") from None
        try:
            os.chmod(tmp, _umask_mode())
            os.replace(tmp, target)
        except OSError as exc:
            raise OutputError(f"{path}: cannot write: {exc.strerror}") from None
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _umask_mode() -> int:
    """The mode a plain ``open(path, "w")`` would give (mkstemp makes 0600 files)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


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
    target, in_place = output_target(path)
    if not in_place:
        ensure_parent(target)
    folder = tempfile.gettempdir() if in_place else os.path.dirname(os.path.abspath(target))
    base, ext = os.path.splitext(os.path.basename(target))
    try:
        fd, tmp = tempfile.mkstemp(prefix="." + base + ".", suffix=".tmp" + (suffix or ext), dir=folder)
    except OSError as exc:
        raise OutputError(f"{path}: cannot write: {exc.strerror}") from None
    os.close(fd)
    return tmp


def commit_tmp(tmp: str, path: str | os.PathLike) -> None:
    """Rename ``tmp`` over ``path`` (a device or FIFO: copy into it); OutputError on failure."""
    try:
        target, in_place = output_target(path)
        if in_place:
            with open(tmp, "rb") as src, open(target, "wb") as dst:
                shutil.copyfileobj(src, dst)
            os.unlink(tmp)
        else:
            os.chmod(tmp, _umask_mode())
            os.replace(tmp, target)
    except OutputError:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    except OSError as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise OutputError(f"{path}: cannot write: {exc.strerror}") from None
