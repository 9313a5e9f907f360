"""The limb search's partial re-rendering gives the renderer's silhouettes bit for bit."""

import numpy as np
from conftest import ring_cameras

from mvtrack.fitrender import _make_renderer, _SilhouetteRenderer
from mvtrack.kinematics import forward_kinematics, rest_pose
from mvtrack.rotations import exp_so3


def _perturbed(body, pose, rng, parts):
    cand = pose.copy()
    for j in parts:
        cand.R_local[j] = cand.R_local[j] @ exp_so3(rng.normal(scale=0.6, size=3))
    return cand


def test_partial_silhouettes_equal_full_renders(body, rng):
    cams = ring_cameras(3, 3.0, 1.4, (160, 120), 150.0)
    # a camera so close that parts cross its near plane (the clipped-triangle path)
    cams = list(cams) + list(ring_cameras(1, 0.35, 1.2, (160, 120), 150.0))
    rend = _make_renderer(body, cams)
    sil = _SilhouetteRenderer(rend, body)
    pose = rest_pose(body)
    P = len(body.parts)
    checked = 0
    for trial in range(40):
        if trial % 10 == 0:   # a new base pose now and then (the search accepting a candidate)
            pose = _perturbed(body, pose, rng, range(1, P))
        T_base = forward_kinematics(body, pose)
        k = int(rng.integers(0, 4)) if trial % 7 else P   # mostly one limb, sometimes everything
        parts = rng.choice(np.arange(1, P), size=min(k, P - 1), replace=False)
        T = forward_kinematics(body, _perturbed(body, pose, rng, parts))
        masks = sil.masks(T, T_base)
        for i in range(len(cams)):
            full = rend.render(T, i)[0] > 0
            assert np.array_equal(masks[i], full), (trial, i)
            checked += int(full.any())
    assert checked > 40


def test_forward_kinematics_from_a_reference_is_bitwise_equal(body, rng):
    from mvtrack.fitrender import _fk_from

    P = len(body.parts)
    ref = _perturbed(body, rest_pose(body), rng, range(P))
    T_ref = forward_kinematics(body, ref)
    for trial in range(30):
        parts = rng.choice(np.arange(P), size=int(rng.integers(0, 4)), replace=False)
        pose = _perturbed(body, ref, rng, parts)
        if trial % 10 == 9:
            pose = type(pose)(pose.R_local, pose.t_root + rng.normal(size=3))
        assert np.array_equal(_fk_from(body, pose, ref, T_ref), forward_kinematics(body, pose)), trial
