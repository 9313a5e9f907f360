"""The background behind a subject that the background model holds, learned while tracking.

A temporal median of a video whose subject stays in place holds the subject; so does a first
frame taken as the background (:meth:`mvtrack.keyframes.KeyFrames.find_holes`). Such a view's
*hole* (its pixels whose background is unknown) tells the silhouette checks nothing, so a limb
that leaves it is not pulled out of it by the silhouettes. Once the tracked model has left a hole
pixel, the frame shows the background there: :class:`HoleFiller` collects those colours at trusted
frames (written ``ok``), and where :data:`FILL_OBSERVATIONS` of them agree the pixel takes that
colour as its background and leaves the hole.

Determinism: the foreground masks are computed in the reader thread, ahead of the solve. A colour
learned at frame ``k`` takes effect in the masks of frame ``k + FILL_LAG`` exactly (the reader waits
for the solve when it is further ahead: :meth:`HoleFiller.models`), and in the holes the solve uses
from that frame on, so a run's outcome does not depend on thread timing. What is learned depends on
the frames tracked so far in the run, at their written poses and as the key-frame policy trusted them
(the output holds both): a resumed run observes them again before it goes on
(:meth:`mvtrack.keyframes.KeyFrames.replay_background`).
"""

from __future__ import annotations

import threading
from typing import Sequence

import numpy as np

#: Agreeing background observations (within the view's colour tolerance) at trusted frames before a
#: hole pixel takes that colour; a disagreeing one starts the count again (a part the model missed
#: that passes, a shadow).
FILL_OBSERVATIONS = 4
#: Frames between two observations: a pixel's observations span at least
#: ``(FILL_OBSERVATIONS - 1) * FILL_EVERY`` frames (a quarter of a second at 60 frames/s), longer
#: than a mistracked limb usually rests in one place; the cost is spread too.
FILL_EVERY = 5
#: A pixel is observed only this far (px at 240 rows) outside the tracked model's silhouette. Small,
#: because what the holes hide that matters is the band along the subject's outline, which the
#: subject leaves by a few pixels only. Measured without a clip (harness recordings, mean joint
#: error, mm; docs/robustness.md): on the punch, spin, pitch and MJPG punch (14.2, 17.4, 36.0, 20.8
#: with the holes kept), 6 px with 3 observations every 3 frames gave 37.3, 38.6, 36.4, 16.6; 10 px
#: with 4 every 5: 22.0, 15.9, 36.1, 32.8; 2 px with 4 every 5: 20.2, 10.0, 10.5, 15.5, and on all
#: 12 runs without a clip a sum of 134.7 against 188.5 (session 6). Session 8, the runs reproducible
#: and the long memory's rule off while filling: 2 px broke the paper 3.3 pitch (33.0 mm against 8.9
#: with the holes kept), 4 px the spin (49.9 mm, a frame over 100); 3 px: every one of the 13 no-clip
#: harness runs under 30 mm with no frame over 100 mm (the 12 short ones' sum 149.2 against 188.9,
#: the 3000-frame sequence 12.1 mm against 33.8), the paper pitch 9.4 mm (docs/robustness.md).
FILL_MARGIN_PX = 3
#: Frames from a frame's observations to the first masks that use them (at least 2: the solve of a
#: frame waits for the masks of the next one; more than the reader's lead, so it seldom waits).
FILL_LAG = 8


class HoleFiller:
    """Per view background models whose holes shrink as the subject leaves them.

    Args:
        foreground: per view :class:`~mvtrack.foreground.ForegroundModel` (as the holes were found).
        holes: per view (H, W) bool hole, or None.
        tolerance: per view, the largest per-channel difference (grey levels) of two observations
            of one background colour.
    """

    def __init__(self, foreground: Sequence, holes: Sequence, tolerance: Sequence[float]):
        if not (len(foreground) == len(holes) == len(tolerance)):
            raise ValueError(f"HoleFiller: expected one model, hole and tolerance per view, got "
                             f"{len(foreground)}, {len(holes)}, {len(tolerance)}")
        self.base = list(foreground)
        self.tolerance = [float(t) for t in tolerance]
        #: per view flat indices of the first holes' pixels (the colours the reader samples), or None
        self.index = [None if h is None else np.flatnonzero(h) for h in holes]
        self._shape = [None if h is None else h.shape for h in holes]
        n = [0 if i is None else i.size for i in self.index]
        self._colour = [np.zeros((k, 3), np.float32) for k in n]
        self._count = [np.zeros(k, np.int32) for k in n]
        self._filled = [np.zeros(k, bool) for k in n]
        self._dropped: set = set()
        self._last = None
        # (effective frame, view, model, hole) in the order learned; guarded by _cond
        self._entries: list = []
        self._done = -1
        self._reader_at = -1     # the last frame the reader asked models for
        self._main_at = -1       # ... and the solve holes for
        self._closed = False
        self._cond = threading.Condition()
        self._current = [None if h is None else np.asarray(h, bool) for h in holes]

    @property
    def filled(self) -> int:
        """Pixels learned so far (all views)."""
        return int(sum(np.count_nonzero(f) for f in self._filled))

    @property
    def active(self) -> bool:
        return any(i is not None and i.size for vi, i in enumerate(self.index) if vi not in self._dropped)

    # ---- the reader's side ----------------------------------------------------------------
    def models(self, index: int) -> list:
        """Per view foreground model for the masks of run frame ``index`` (0: the first frame);
        waits until the solve has learned what applies to it."""
        with self._cond:
            self._reader_at = index
            while self._done < index - FILL_LAG and not self._closed:
                self._cond.wait(timeout=0.1)
            out = list(self.base)
            for eff, vi, model, _ in self._entries:
                if eff <= index:
                    out[vi] = model
            return out

    def colours(self, vi: int, view: np.ndarray) -> np.ndarray | None:
        """(n, 3) float32 colours of ``view`` (H, W, 3) at view ``vi``'s first hole, or None."""
        idx = self.index[vi]
        if idx is None or vi in self._dropped:
            return None
        return view.reshape(-1, view.shape[-1])[idx].astype(np.float32)

    def close(self) -> None:
        """No more frames will be solved: a waiting reader returns."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    # ---- the solve's side -----------------------------------------------------------------
    def holes(self, index: int) -> list:
        """Per view hole of run frame ``index`` (as its masks were computed)."""
        with self._cond:
            self._main_at = index
            out = list(self._current)
            entries = list(self._entries)
        for eff, vi, _, hole in entries:
            if eff <= index:
                out[vi] = hole
        return [None if vi in self._dropped else h for vi, h in enumerate(out)]

    def at(self, index: int) -> None:
        """Both sides are at run frame ``index`` (a replay of a resumed run's history, no reader yet):
        what applies from there on becomes the base."""
        with self._cond:
            self._reader_at = self._main_at = index

    def drop(self, views) -> None:
        """These views' silhouettes are not used: nothing more is learned there."""
        self._dropped |= set(views)

    def learn(self, index: int, trusted: bool, renders, colours, scale: float = 1.0) -> int:
        """Observe run frame ``index``: at a trusted frame, the hole pixels outside its model's
        silhouette show the background. Must be called once for every frame, in order (the
        reader's masks wait for it). Returns the pixels filled.

        Args:
            index: run frame (0: the first frame).
            trusted: the frame was written ok.
            renders: per view (labels, depth) of the model at the frame's written pose.
            colours: per view (n, 3) colours at the first holes (:meth:`colours`; None where none).
            scale: image rows / 240 (the margin's scale).
        """
        import cv2

        from .foreground import ForegroundModel
        from .silhouette import Background, disc

        filled_now = 0
        new = []
        if trusted and (self._last is None or index - self._last >= FILL_EVERY):
            self._last = index
            margin = disc(FILL_MARGIN_PX * scale)
            for vi, idx in enumerate(self.index):
                if idx is None or vi in self._dropped or colours[vi] is None or self._filled[vi].all():
                    continue
                grown = cv2.dilate((renders[vi][0] > 0).astype(np.uint8), margin)
                c = colours[vi]
                free = (grown.reshape(-1)[idx] == 0) & ~self._filled[vi]
                same = np.abs(c - self._colour[vi]).max(axis=1) <= self.tolerance[vi]
                cnt = self._count[vi]
                grow = free & same & (cnt > 0)
                reset = free & ~grow
                self._colour[vi][grow] = ((self._colour[vi][grow] * cnt[grow, None] + c[grow])
                                          / (cnt[grow, None] + 1))
                cnt[grow] += 1
                self._colour[vi][reset] = c[reset]
                cnt[reset] = 1
                done = free & (cnt >= FILL_OBSERVATIONS)
                if not done.any():
                    continue
                self._filled[vi] |= done
                filled_now += int(np.count_nonzero(done))
                model = self._latest(vi)
                mean = np.array(model.mean, np.float32)
                mean.reshape(-1, 3)[idx[done]] = self._colour[vi][done]
                sigma = None
                if model.sigma is not None:
                    sigma = np.array(model.sigma, np.float32)
                    sigma.reshape(-1)[idx[done]] = np.median(model.sigma)
                hole = np.zeros(self._shape[vi], bool)
                hole.reshape(-1)[idx[~self._filled[vi]]] = True
                new.append((index + FILL_LAG, vi,
                            ForegroundModel(Background(mean, sigma), model.options), hole if hole.any() else None))
        with self._cond:
            self._entries.extend(new)
            self._prune()
            self._done = max(self._done, index)
            self._cond.notify_all()
        return filled_now

    def _prune(self) -> None:
        """Drop the entries both sides are past (a later one of the same view applies to both);
        the first of those becomes the base. Call with ``_cond`` held."""
        at = min(self._reader_at, self._main_at)
        keep = []
        for k, (eff, vi, model, hole) in enumerate(self._entries):
            later = any(v == vi and e <= at for e, v, _, _ in self._entries[k + 1:])
            if later:
                continue
            if eff <= at:   # applies to both sides from now on
                self.base[vi], self._current[vi] = model, hole
                continue
            keep.append((eff, vi, model, hole))
        self._entries = keep

    def _latest(self, vi: int):
        with self._cond:
            for _, v, model, _ in reversed(self._entries):
                if v == vi:
                    return model
        return self.base[vi]
