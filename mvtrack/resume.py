"""Continue an interrupted ``mvtrack track`` run (``--resume``) with the same result.

``track`` streams one pose line per frame (flushed), so a crash, a SIGKILL or
a power cut leaves a valid prefix of the output, possibly followed by one cut
line. :func:`load_state` cuts that line off and reads back what the tracker
carries from frame to frame; ``track(..., resume=state)`` then re-opens the
video at the last complete frame (as the reference image, not written again)
and appends the rest.

Determinism contract (what makes a resumed run equal an uninterrupted one,
bit for bit, on the same machine and software):

- The tracker's state between frames is exactly what the output holds: after
  writing a frame, the tracker continues from the pose *as written*
  (:func:`as_written`: the file's 10-decimal rounding and the reader's
  re-orthonormalisation), never from the unrounded pose in memory.
- The motion prediction uses the last two written poses; the residual history
  of the loss test is the written ``residual`` of the last ok frames
  (:data:`mvtrack.tracker.RESIDUAL_HISTORY` of them, the initial line
  excluded); the loss state follows from the status and flags of the last
  written frame (a lost or diverged frame is followed by ``lost`` frames until
  a recovery); a camera frozen in the last frame is stale in the next one.
- Random point subsets (``max_points``) are seeded per frame from
  ``(seed, frame)``, not from a generator that runs through the sequence.
- Nothing else is carried: the reference image is the video frame itself
  (decoded again; lossless or not, decoding is deterministic), the numba
  kernels are serial and the options are the command line's.

A resume with other options (iterations, levels, cameras, ...) than the
interrupted run is the user's choice; it is not detectable from the file and
gives a different continuation.
"""

from __future__ import annotations

import logging
import os
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from .errors import InputError, OutputError
from .kinematics import forward_kinematics, pose_from_world
from .posefile import PoseReader, truncate_to_complete

log = logging.getLogger(__name__)

#: Decimals of the transforms in a pose file (``PoseFrame.to_json``).
FILE_DECIMALS = 10
#: Frames whose status, flags and terms are handed back (the key-frame policy looks back on 64, its
#: long memory of the overlaps on keyframes.LONG_MEMORY_S seconds: 2400 frames at 120 frames/s).
RECENT_RECORDS = 2400
#: Largest difference (m, or rotation-matrix entries) between the first line of
#: an output being resumed and the initial pose: beyond it the output belongs to
#: another run.
INIT_MATCH_TOL = 1e-6


def as_written(T_world_part: np.ndarray) -> np.ndarray:
    """(P, 4, 4) transforms exactly as a pose file gives them back when read.

    Equal, bit for bit, to ``PoseReader`` of ``PoseFrame.to_json`` (tested):
    entries rounded to :data:`FILE_DECIMALS` decimals, rotations
    re-orthonormalised by the reader.
    """
    T = np.asarray(T_world_part, float)
    R = np.round(T[:, :3, :3], FILE_DECIMALS)   # a float prints and parses back to itself
    # rotations.orthonormalize, with the SVDs batched (same LAPACK routine per matrix)
    U, _, Vt = np.linalg.svd(R)
    sign = np.sign(np.linalg.det(U @ Vt))
    out = np.zeros_like(T)
    for j in range(len(T)):
        out[j, :3, :3] = U[j] @ np.diag([1.0, 1.0, sign[j]]) @ Vt[j]
    out[:, :3, 3] = np.round(T[:, :3, 3], FILE_DECIMALS)
    out[:, 3, 3] = 1.0
    return out


@dataclass
class ResumeState:
    """What a resumed ``track`` continues from (read back from its output).

    Attributes:
        frame: the last complete frame of the output (the new run's reference frame).
        n_written: complete frames in the output.
        T: (P, 4, 4) its pose, as written.
        T_prev: (P, 4, 4) the pose of the frame before it, or None (for the prediction).
        history: written residuals of the last ok tracked frames (oldest first).
        lost: the last frame started or continued a loss (the following frames stay lost
            until recovered; :func:`mvtrack.tracker.next_loss_state` over the lines).
        flags: the flags of the last frame (views frozen there are stale in the next pair).
        truncated: characters of a cut-off last line that were removed.
        recent: (status, flags, terms) of the last :data:`RECENT_RECORDS` frames, oldest first
            (the key-frame policy's state, :class:`mvtrack.keyframes.KeyFrames`).
        template_frame: the frame the templates in use were registered from
            (:func:`mvtrack.keyframes.requests_templates`; the run's first frame if none asked), or
            None when that is the last frame (the resumed run registers them from it, as the
            uninterrupted one would).
        template_T: (P, 4, 4) that frame's pose as written, or None.
    """

    frame: int
    n_written: int
    T: np.ndarray
    T_prev: np.ndarray | None
    history: list
    lost: bool
    flags: list = field(default_factory=list)
    truncated: int = 0
    recent: list = field(default_factory=list)
    template_frame: int | None = None
    template_T: np.ndarray | None = None


def load_state(path: str | os.PathLike, body, start: int, history_len: int | None = None,
               init_T: np.ndarray | None = None) -> ResumeState | None:
    """Prepare an existing ``track`` output for appending; None if it has no complete frame.

    Cuts a partial last line off the file (a crash mid-write), checks that its
    frames are ``start, start+1, ...`` without gaps and, if ``init_T`` is given,
    that its first line is that initial pose.

    Raises:
        InputError: the file is not a pose file of this body, or its frames are not
            consecutive from ``start``, or it starts from another initial pose.
        OutputError: the file cannot be read or cut.
    """
    from .keyframes import requests_templates
    from .tracker import RESIDUAL_HISTORY, STATUS_OK, next_loss_state, policy_status

    path = os.fspath(path)
    if history_len is None:
        history_len = RESIDUAL_HISTORY
    if not os.path.exists(path):
        return None
    if os.path.isdir(path):
        raise OutputError(f"{path}: is a folder, not a pose file")
    try:
        size = os.path.getsize(path)
        truncate_to_complete(path)
        cut = size - os.path.getsize(path)
    except OSError as exc:
        raise OutputError(f"{path}: cannot resume: {exc.strerror}") from None
    if cut:
        log.warning("%s: removed a cut-off last line (%d bytes) before resuming", path, cut)
    reader = PoseReader(path, strict=True)
    last = prev = None
    history: deque = deque(maxlen=history_len)
    recent: deque = deque(maxlen=RECENT_RECORDS)
    n = 0
    lost = False
    template = None
    for f in reader:
        want = start + n
        if f.frame != want:
            what = "first frame" if n == 0 else f"line {n + 1}"
            raise InputError(f"{path}: cannot resume: {what} is frame {f.frame}, expected frame {want} "
                             f"(an output of track --start {start}?)")
        if n == 0 and init_T is not None:
            # the tracker writes the initial pose through its joints (child origins from the body)
            T_init = forward_kinematics(body, pose_from_world(body, np.asarray(init_T, float)))
            if np.abs(f.T_array(body, path) - T_init).max() > INIT_MATCH_TOL:
                raise InputError(f"{path}: cannot resume: its first frame is not the initial pose given "
                                 f"by --init (an output of another run?)")
        if policy_status(f.status) == STATUS_OK and not f.extra.get("init", False):
            r = f.extra.get("residual")
            if not isinstance(r, (int, float)) or isinstance(r, bool):
                raise InputError(f"{path}: line {n + 1}: cannot resume: no residual (not a track output)")
            history.append(float(r))
        flags, terms = list(f.extra.get("flags", []) or []), dict(f.extra.get("terms", {}) or {})
        lost = next_loss_state(lost, f.status, flags)
        if n == 0 or requests_templates(flags, terms):
            template = f
        recent.append((policy_status(f.status), flags, terms))
        prev, last = last, f
        n += 1
    if last is None:
        return None
    return ResumeState(frame=last.frame, n_written=n, T=last.T_array(body, path),
                       T_prev=None if prev is None else prev.T_array(body, path), history=list(history),
                       lost=lost,
                       flags=list(last.extra.get("flags", [])), truncated=cut, recent=list(recent),
                       template_frame=None if template is last else template.frame,
                       template_T=None if template is last else template.T_array(body, path))
