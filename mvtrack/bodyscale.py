"""Scaling of a body model: its overall size, the lengths of paired limbs and its girth.

:func:`scale_body` makes a body of another size from a body model (fit-init's
``--fit-body`` fits the factors, see :mod:`mvtrack.fitinit`); :func:`limb_groups`
names the paired limb segments whose lengths it scales.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .body import Body


def limb_groups(body: Body) -> dict[str, list[int]]:
    """Paired limb segments whose lengths are fitted: stem -> part indices.

    A group is every pair ``<stem>_l`` / ``<stem>_r`` (``upper_arm``, ``forearm``,
    ``thigh``, ``shin`` for the default body).
    """
    groups: dict[str, list[int]] = {}
    for j, name in enumerate(body.names):
        for suf in ("_l", "_r"):
            if name.endswith(suf):
                groups.setdefault(name[: -len(suf)], []).append(j)
    return {k: v for k, v in groups.items() if len(v) == 2}


def scale_body(body: Body, scale: float = 1.0, lengths: dict[str, float] | None = None,
               girth: float = 1.0) -> Body:
    """A body ``scale`` times larger with the listed limb groups' lengths scaled, ``girth`` times thicker.

    A length factor ``f`` of a group stretches each of its parts' meshes and
    markers along the part's z axis (the limb axis at rest) and scales the
    joint offsets of its children by ``f``. ``girth`` scales every part's mesh
    and markers across its z axis (the radii of limbs and trunk; joint offsets
    are kept). The root's rest position is kept (the pose carries the root
    position).
    """
    lengths = lengths or {}
    groups = limb_groups(body)
    unknown = set(lengths) - set(groups)
    if unknown:
        raise ValueError(f"unknown limb groups {sorted(unknown)} (have {sorted(groups)})")
    factor = np.ones(len(body.parts))
    for g, f in lengths.items():
        factor[groups[g]] = f
    parts = []
    par = body.parent_index
    for j, p in enumerate(body.parts):
        zs = np.array([girth, girth, factor[j]])
        joint = np.asarray(p.joint, float).copy()
        if par[j] >= 0:
            joint = joint * factor[par[j]] * scale
        parts.append(replace(p, joint=joint, vertices=p.vertices * zs * scale,
                             markers={k: (np.asarray(v, float) * zs * scale).tolist() for k, v in p.markers.items()},
                             shape=None))
    return Body(body.name, tuple(parts))
