"""The renderers of a fit.

:func:`_make_renderer` makes the numba region renderer
(:class:`mvtrack.render.Renderer`) a fit works with, culling back faces where
the body's meshes are closed (checked once per body); :class:`_SilhouetteRenderer`
re-rasterises only the parts a candidate of the limb search moves, with
:func:`_fk_from` its forward kinematics, both bit for bit equal to the full
computation. The renderer and the rasteriser are imported where they are used.
"""

from __future__ import annotations

import logging
from typing import Sequence

import numpy as np

from .body import Body
from .camera import Camera
from .kinematics import Pose, forward_kinematics, place_part

#: Bodies whose meshes were checked for closedness (id -> (body, closed)); the check (trimesh's
#: is_volume of every part) took 16 ms of every renderer a fit made: 1 s of the bench walk's 18 re-fits.
_CLOSED: dict[int, tuple[Body, bool]] = {}
_CLOSED_MAX = 16


def _meshes_closed(body: Body) -> bool:
    """:func:`mvtrack.render._meshes_are_closed` of ``body``, computed once per body object."""
    from .render import _meshes_are_closed

    hit = _CLOSED.get(id(body))
    if hit is not None and hit[0] is body:   # the body is held, so its id is not reused meanwhile
        return hit[1]
    closed = _meshes_are_closed(body)
    if len(_CLOSED) >= _CLOSED_MAX:
        _CLOSED.pop(next(iter(_CLOSED)))
    _CLOSED[id(body)] = (body, closed)
    return closed


def _fk_from(body: Body, pose: Pose, ref_pose: Pose, ref_T: np.ndarray) -> np.ndarray:
    """``forward_kinematics(body, pose)`` bit for bit, given ``ref_T`` of a pose ``ref_pose`` that
    differs in a few local rotations: only the parts below a changed joint are recomputed (with
    :func:`mvtrack.kinematics.forward_kinematics`'s own arithmetic; tested equal bitwise)."""
    if not np.array_equal(pose.t_root, ref_pose.t_root):
        return forward_kinematics(body, pose)
    dirty = (pose.R_local != ref_pose.R_local).any(axis=(1, 2))
    T = ref_T.copy()
    if not dirty.any():
        return T
    par = body.parent_index
    for j in range(int(np.argmax(dirty)), len(body.parts)):
        if par[j] >= 0 and dirty[par[j]]:
            dirty[j] = True
        if dirty[j]:
            place_part(body, pose, T, j)
    return T


class _SilhouetteRenderer:
    """Silhouettes (``labels > 0``) of a numba :class:`~mvtrack.render.Renderer`'s views, equal to
    its renders', re-rasterising only the parts whose pose differs from a base pose.

    A silhouette is the union of the parts' coverages, and the rasteriser's coverage of a
    triangle depends on nothing but that triangle (the depth test only picks the label): the
    silhouette at ``T`` is the silhouette of the parts that did not move (rendered once per base
    pose and set of moved parts) united with the moved parts' own render. The moved parts are
    the parts whose ``T`` differs from the base's in any bit; their camera poses are the rows of
    the product the renderer itself forms, so every vertex lands on the same pixel. The limb
    search scores hundreds of candidates that each move one limb: measured on the bench walk's
    re-fits, the search's renders 2.5 -> ~1 s.
    """

    def __init__(self, renderer, body: Body):
        from . import raster

        self._raster = raster
        self.r = renderer
        self.body = body
        self.P = len(body.parts)
        self._packs: dict = {}
        self._base: np.ndarray | None = None
        self._static: dict = {}

    def _pack(self, parts: tuple):
        if parts not in self._packs:
            self._packs[parts] = self._raster.pack_meshes([(self.body.parts[j].vertices, self.body.parts[j].faces)
                                                           for j in parts])
        return self._packs[parts]

    def _render(self, T: np.ndarray, parts: tuple) -> list[np.ndarray]:
        r = self.r
        if not parts:
            return [np.zeros((c.height, c.width), bool) for c in r.cameras]
        v, vp, f, fl = self._pack(parts)
        sel = list(parts)
        out = []
        for i, cam in enumerate(r.cameras):
            T_cam_part = np.ascontiguousarray(r._T_cam_world[i] @ T)     # as Renderer._numba_render forms it
            labels, _ = self._raster.render_view(v, vp, f, fl, np.ascontiguousarray(T_cam_part[sel]), r._K[i],
                                                 cam.width, cam.height, r.near, r.cull_back)
            out.append(labels > 0)
        return out

    def masks(self, T: np.ndarray, T_base: np.ndarray) -> list[np.ndarray]:
        """Per view (H, W) bool silhouette at ``T``; ``T_base``: the pose the candidates vary."""
        if self._base is None or not np.array_equal(self._base, T_base):
            self._base = T_base.copy()
            self._static = {}
        moved = tuple(int(j) for j in np.flatnonzero((T != T_base).any(axis=(1, 2))))
        if len(moved) * 2 > self.P:
            return self._render(T, tuple(range(self.P)))
        if moved not in self._static:
            self._static[moved] = self._render(T_base, tuple(j for j in range(self.P) if j not in moved))
        static = self._static[moved]
        if not moved:
            return [m.copy() for m in static]
        return [a | b for a, b in zip(static, self._render(T, moved))]


def _make_renderer(body: Body, cameras: Sequence[Camera], cull_back: bool | None = None):
    """The numba region renderer (the fit makes many: its info line is held back)."""
    from .render import Renderer

    if cull_back is None:
        cull_back = _meshes_closed(body)
    rlog = logging.getLogger("mvtrack.render")
    level = rlog.level
    rlog.setLevel(max(level, logging.WARNING))
    try:
        return Renderer(body, cameras, backend="numba", cull_back=cull_back)
    finally:
        rlog.setLevel(level)
