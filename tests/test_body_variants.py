"""The shipped body variants (configs/body_small.yaml, body_large.yaml): valid, as tall as stated,
feet on the floor, proportions of the default body, and the built-in motions run on them."""

from __future__ import annotations

import os

import numpy as np
import pytest

from mvtrack import motions as M
from mvtrack.body import default_body_path, load_body
from mvtrack.kinematics import forward_kinematics, markers_world, rest_pose

CONFIGS = os.path.dirname(default_body_path())
#: name -> (standing height m, length scale, radius scale) relative to the 1.75 m default.
VARIANTS = {"body_small.yaml": (1.60, 1.60 / 1.75, 1.60 / 1.75 * 0.90),
            "body_large.yaml": (1.90, 1.90 / 1.75, 1.90 / 1.75 * 1.15)}


@pytest.fixture(scope="module", params=sorted(VARIANTS))
def variant(request):
    return request.param, load_body(os.path.join(CONFIGS, request.param))


def _radial(part):
    return np.hypot(part.vertices[:, 0], part.vertices[:, 1]).max()


def test_variant_has_the_default_structure_and_stated_size(body, variant):
    name, b = variant
    height, sL, sR = VARIANTS[name]
    assert b.names == body.names and b.layout.n == 39
    for p, q in zip(b.parts, body.parts):
        assert p.parent == q.parent and p.dof == q.dof and p.markers.keys() == q.markers.keys()
        np.testing.assert_allclose(p.joint, sL * np.asarray(q.joint), atol=1e-5)
        for k in p.markers:
            np.testing.assert_allclose(p.markers[k], sL * np.asarray(q.markers[k]), atol=1e-5)
    T = forward_kinematics(b, rest_pose(b))
    V = M.world_vertices(b, T[None])[0]
    assert abs(V[:, 2].min()) < 1e-4  # soles on the floor in the rest pose
    assert V[:, 2].max() == pytest.approx(height, abs=2e-3)
    names, mk = markers_world(b, T)
    assert mk[names.index("head_top"), 2] == pytest.approx(height, abs=2e-3)
    for part in ("abdomen", "thigh_r", "upper_arm_l"):  # limbs and trunk thicker or slimmer
        assert _radial(b.parts[b.index[part]]) == pytest.approx(sR * _radial(body.parts[body.index[part]]), rel=0.02)


def test_variant_meshes_closed(variant):
    import trimesh

    for p in variant[1].parts:
        m = trimesh.Trimesh(p.vertices, p.faces, process=False)
        assert m.is_watertight or all(s.is_watertight for s in m.split(only_watertight=False)), p.name


@pytest.mark.parametrize("motion,fps", [("pitch", 30.0), ("kick", 60.0), ("cartwheel", 60.0)])
def test_builtin_motions_run_on_the_variants(variant, motion, fps):
    b = variant[1]
    spec = M.MOTIONS[motion]
    poses = spec.fn(b, int(round(spec.duration * fps)), fps, np.random.default_rng(0))
    c = M.clearance(b, poses)
    assert c.min() > -1e-6 and c.max() < 0.015
    assert M.limit_violations(b, poses) == []
