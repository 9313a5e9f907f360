"""The numba outline and coverage terms (mvtrack.fitterms) against fit-init's numpy reference: equal."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from conftest import ring_cameras

from mvtrack import fitresiduals, fitterms
from mvtrack.camera import Camera
from mvtrack.fitlevels import _smooth_gradients
from mvtrack.fitresiduals import _outline, _silhouette_terms
from mvtrack.kinematics import Pose, forward_kinematics, rest_pose
from mvtrack.render import Renderer
from mvtrack.rotations import exp_so3
from mvtrack.silhouette import signed_distance

def _reference_pixels(model, fg, border):
    return np.nonzero(_outline(model, border)), np.nonzero(fg & ~model), np.nonzero(model)


@pytest.mark.parametrize("border", [(True,) * 4, (False,) * 4, (True, False, False, True), (False, True, True, False)])
def test_region_pixels_equal_the_erosion_of_the_reference(rng, border):
    for _ in range(5):
        noise = cv2.GaussianBlur(rng.normal(size=(37, 53)).astype(np.float32), (0, 0), 2.0)
        model = noise > 0.05                      # blobs touching every edge of the box
        fg = np.roll(model, (2, -3), axis=(0, 1)) | (rng.random(model.shape) < 0.02)
        ov, ou, qv, qu, mv, mu = fitterms.region_pixels(model, fg, *border)
        (rv, ru), (rqv, rqu), (rmv, rmu) = _reference_pixels(model, fg, border)
        for a, b in ((ov, rv), (ou, ru), (qv, rqv), (qu, rqu), (mv, rmv), (mu, rmu)):
            np.testing.assert_array_equal(a, b)


def _scene(body, rng, skew: float):
    cam = ring_cameras(1)[0]
    K = cam.K.copy()
    K[0, 1] = skew
    cam = Camera(cam.name, cam.size, K=K, dist=np.zeros(5), R_world_cam=cam.R_world_cam,
                 t_world_cam=cam.t_world_cam)
    rend = Renderer(body, [cam], backend="numba")
    pose = rest_pose(body)
    labels, depth = rend.render(forward_kinematics(body, pose), 0)
    R = pose.R_local.copy()
    for j in range(len(R)):                       # the target: every joint turned, the body moved
        ax = rng.normal(size=3)
        R[j] = R[j] @ exp_so3(ax / np.linalg.norm(ax) * np.deg2rad(12.0))
    target, _ = rend.render(forward_kinematics(body, Pose(R, pose.t_root + [0.04, -0.03, 0.02])), 0)
    return cam, labels, depth, target > 0


def _assert_same_chunks(ref, new):
    """Bit for bit: a re-fit's outcome can hinge on the last bit (long runs are chaotic)."""
    assert len(ref) == len(new)
    for a, b in zip(ref, new):
        assert len(a) == len(b) == 6
        for x, y in zip(a, b):
            assert x.shape == y.shape and x.dtype == y.dtype
            np.testing.assert_array_equal(y, x)


@pytest.mark.parametrize("caps", [(2500, 2500), (97, 61)])
@pytest.mark.parametrize("skew", [0.0, 0.8])
def test_terms_equal_the_numpy_reference_bit_for_bit(body, rng, monkeypatch, caps, skew):
    monkeypatch.setattr(fitresiduals, "MAX_OUTLINE_PER_VIEW", caps[0])
    monkeypatch.setattr(fitresiduals, "MAX_COVERAGE_PER_VIEW", caps[1])
    cam, labels, depth, fg = _scene(body, rng, skew)
    sdf, gx, gy = _smooth_gradients(signed_distance(fg))
    model = labels > 0
    args = (1.0, 0.7, 1.5)
    # the whole view, then a box around the subject (offset, no image border on its edges)
    _assert_same_chunks(_silhouette_terms(cam, model, labels, depth, fg, sdf, gx, gy, *args),
                        fitterms.silhouette_terms(cam, model, labels, depth, fg, sdf, gx, gy, *args))
    rows, cols = np.flatnonzero((model | fg).any(axis=1)), np.flatnonzero((model | fg).any(axis=0))
    y0, y1, x0, x1 = rows[0] - 2, rows[-1] + 3, cols[0] - 2, cols[-1] + 3
    box = (slice(y0, y1), slice(x0, x1))
    crop = [a[box] for a in (model, labels, depth, fg, sdf, gx, gy)]
    ref = _silhouette_terms(cam, crop[0], *crop[1:], *args, offset=(x0, y0), border=(False,) * 4)
    assert len(ref) == 2 and len(ref[0][0]) > 0 and len(ref[1][0]) > 0   # outline and coverage rows
    _assert_same_chunks(ref, fitterms.silhouette_terms(cam, crop[0], *crop[1:], *args, offset=(x0, y0),
                                                       border=(False,) * 4))
    # one colour class: a region of some parts only
    region = np.isin(labels, [3, 4, 5, 9])
    _assert_same_chunks(_silhouette_terms(cam, region, labels, depth, fg, sdf, gx, gy, *args),
                        fitterms.silhouette_terms(cam, region, labels, depth, fg, sdf, gx, gy, *args))


def test_terms_of_an_empty_region_or_target(body, rng):
    cam, labels, depth, fg = _scene(body, rng, 0.0)
    sdf, gx, gy = _smooth_gradients(signed_distance(fg))
    empty = np.zeros_like(fg)
    for model, target in ((empty, fg), (labels > 0, empty)):
        ref = _silhouette_terms(cam, model, labels, depth, target, sdf, gx, gy, 1.0, 1.0, 1.5)
        _assert_same_chunks(ref, fitterms.silhouette_terms(cam, model, labels, depth, target, sdf, gx, gy,
                                                           1.0, 1.0, 1.5))
    assert fitterms.silhouette_terms(cam, empty, labels, depth, fg, sdf, gx, gy, 1.0, 1.0, 1.5) == []
