"""Image preprocessing: grey, gradients, pyramid geometry, undistortion."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from mvtrack.camera import Camera
from mvtrack.imageops import (Undistorter, bilinear, build_pyramid, gradients, half, level_camera,
                              max_levels, to_grey)


def test_to_grey_matches_opencv_and_is_float32(rng):
    bgr = rng.integers(0, 256, (12, 17, 3), dtype=np.uint8)
    g = to_grey(bgr)
    assert g.dtype == np.float32 and g.shape == (12, 17)
    np.testing.assert_array_equal(g, cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(np.float32))
    out = np.zeros((12, 17), np.float32)
    assert to_grey(bgr[:, :, 0], out) is out
    np.testing.assert_array_equal(out, bgr[:, :, 0])


def test_gradients_are_central_differences():
    uu, vv = np.meshgrid(np.arange(20.0), np.arange(15.0))
    img = (3.0 * uu - 2.0 * vv + 0.1 * uu * vv).astype(np.float32)
    gx, gy = gradients(img)
    np.testing.assert_allclose(gx[1:-1, 1:-1], (3.0 + 0.1 * vv)[1:-1, 1:-1], atol=1e-4)
    np.testing.assert_allclose(gy[1:-1, 1:-1], (-2.0 + 0.1 * uu)[1:-1, 1:-1], atol=1e-4)


def test_half_maps_pixel_centres_like_camera_scaled():
    """A linear ramp survives blur + 2x2 averaging; level pixel i sits at u = 2 i + 0.5."""
    uu, vv = np.meshgrid(np.arange(64.0), np.arange(48.0))
    img = (1.5 * uu + 0.7 * vv + 10).astype(np.float32)
    h = half(img)
    assert h.shape == (24, 32)
    iu, iv = np.meshgrid(np.arange(32.0), np.arange(24.0))
    expect = 1.5 * (2 * iu + 0.5) + 0.7 * (2 * iv + 0.5) + 10
    np.testing.assert_allclose(h[3:-3, 3:-3], expect[3:-3, 3:-3], atol=1e-3)
    cam = Camera("c", (64, 48), K=np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]]))
    lc = level_camera(cam, 1)
    p = np.array([[0.1, -0.05, 2.0]])
    uv0, _ = cam.project(p)
    uv1, _ = lc.project(p)
    np.testing.assert_allclose(uv1, (uv0 + 0.5) / 2 - 0.5, atol=1e-12)
    assert lc.size == (32, 24)
    # odd sizes are cropped, the scale stays one half
    assert half(img[:47, :63]).shape == (23, 31)
    assert level_camera(Camera("c", (63, 47)), 1).size == (31, 23)


def test_pyramid_levels_and_cameras():
    cam = Camera("c", (320, 240), K=np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]]))
    img = np.random.default_rng(1).uniform(0, 255, (240, 320)).astype(np.float32)
    pyr = build_pyramid(img, cam, 3)
    assert [lv.image.shape for lv in pyr] == [(240, 320), (120, 160), (60, 80)]
    assert [lv.camera.size for lv in pyr] == [(320, 240), (160, 120), (80, 60)]
    assert all(lv.gx.dtype == np.float32 for lv in pyr)
    assert max_levels((320, 240)) == 4
    assert max_levels((40, 30)) == 1


def test_undistorter_removes_distortion():
    K = np.array([[250.0, 0, 160.0], [0, 250.0, 120.0], [0, 0, 1]])
    cam = Camera("c", (320, 240), K=K, dist=np.array([-0.25, 0.08, 0.001, -0.0015, 0.0]))
    und = Undistorter(cam)
    assert not und.camera.has_distortion and np.allclose(und.camera.K, K)

    def f(u, v):  # smooth pattern on the undistorted (pinhole) pixel grid
        return 128 + 60 * np.sin(u / 9.0) * np.cos(v / 11.0)

    uu, vv = np.meshgrid(np.arange(320.0), np.arange(240.0))
    pts = np.stack([uu.ravel(), vv.ravel()], 1).reshape(-1, 1, 2)
    und_pts = cv2.undistortPoints(pts, K, cam.dist, P=K).reshape(-1, 2)
    raw = f(und_pts[:, 0], und_pts[:, 1]).reshape(240, 320).astype(np.float32)
    out = und(raw)
    inner = (slice(30, -30), slice(40, -40))
    assert np.abs(out - f(uu, vv))[inner].max() < 1.5
    # without distortion the image passes through
    plain = Undistorter(cam.replace(dist=np.zeros(5)))
    assert plain(raw) is raw


def test_undistorter_halves_then_undistorts_onto_the_level_camera():
    """``level`` halves the view first (the pyramid's step) and undistorts it onto the level's pinhole
    camera: a pattern on the full view's pinhole grid comes out on the level camera's grid."""
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    cam = Camera("c", (640, 480), K=K, dist=np.array([-0.25, 0.08, 0.001, -0.0015, 0.0]))

    def f(u, v):  # smooth pattern on the full camera's undistorted pixel grid
        return 128 + 60 * np.sin(u / 23.0) * np.cos(v / 29.0)

    uu, vv = np.meshgrid(np.arange(640.0), np.arange(480.0))
    pts = np.stack([uu.ravel(), vv.ravel()], 1).reshape(-1, 1, 2)
    und_pts = cv2.undistortPoints(pts, K, cam.dist, P=K).reshape(-1, 2)
    raw = f(und_pts[:, 0], und_pts[:, 1]).reshape(480, 640).astype(np.float32)
    for lens in (cam, cam.replace(dist=np.zeros(5))):
        src = raw if lens.has_distortion else f(uu, vv).astype(np.float32)
        und = Undistorter(lens, 1)
        assert not und.identity and not und.camera.has_distortion
        assert und.camera.size == (320, 240) and np.allclose(und.camera.K, level_camera(cam, 1).K)
        out = und(src)
        assert out.shape == (240, 320) and out.dtype == np.float32
        u1, v1 = np.meshgrid(np.arange(320.0), np.arange(240.0))
        expect = f(2 * (u1 + 0.5) - 0.5, 2 * (v1 + 0.5) - 0.5)     # the level pixel's centre on the full grid
        inner = (slice(20, -20), slice(25, -25))
        assert np.abs(out - expect)[inner].max() < 2.0
        colour = und(np.repeat(src[:, :, None], 3, axis=2).astype(np.uint8))
        assert colour.shape == (240, 320, 3) and colour.dtype == np.uint8
    with pytest.raises(ValueError, match="level: expected a non-negative integer, got -1"):
        Undistorter(cam, -1)


def test_bilinear_sampler():
    img = np.arange(12.0).reshape(3, 4).astype(np.float32)
    np.testing.assert_allclose(bilinear(img, np.array([1.0, 2.5]), np.array([1.0, 0.5])), [5.0, 4.5])


def test_gradient_stack_equals_gradients(rng):
    from mvtrack.imageops import gradient_stack

    img = rng.uniform(0, 255, (31, 45)).astype(np.float32)
    st = gradient_stack(img)
    gx, gy = gradients(img)
    np.testing.assert_array_equal(st[:, :, 0], img)
    np.testing.assert_allclose(st[:, :, 1], gx, atol=1e-4)
    np.testing.assert_allclose(st[:, :, 2], gy, atol=1e-4)
