import numpy as np
import pytest

from mvtrack.camera import (Camera, backproject, image_displacement, look_at, project_cam,
                            projection_jacobian)

K = np.array([[310.0, 0.0, 162.3], [0.0, 295.0, 117.8], [0.0, 0.0, 1.0]])
DIST = np.array([-0.21, 0.07, 0.0012, -0.0008, -0.01])


def test_projection_matches_opencv(rng):
    import cv2

    p = rng.uniform([-1, -1, 2], [1, 1, 5], size=(40, 3))
    uv = project_cam(K, DIST, p)
    ref, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), K, DIST)
    np.testing.assert_allclose(uv, ref[:, 0], atol=1e-9)


@pytest.mark.parametrize("dist", [np.zeros(5), DIST])
def test_projection_jacobian_finite_differences(dist, rng):
    p = rng.uniform([-1, -1, 2], [1, 1, 5], size=(20, 3))
    J = projection_jacobian(K, dist, p)
    eps = 1e-6
    for a in range(3):
        e = np.zeros(3)
        e[a] = eps
        num = (project_cam(K, dist, p + e) - project_cam(K, dist, p - e)) / (2 * eps)
        np.testing.assert_allclose(J[:, :, a], num, rtol=1e-6, atol=1e-5)


def test_backproject_inverts_pinhole(rng):
    p = rng.uniform([-1, -1, 2], [1, 1, 5], size=(30, 3))
    uv = project_cam(K, np.zeros(5), p)
    np.testing.assert_allclose(backproject(K, uv, p[:, 2]), p, atol=1e-12)


def test_eq4_image_displacement_is_projection_jacobian(rng):
    """The paper's eq. (4) is the pinhole projection Jacobian applied to dp."""
    p = rng.uniform([-1, -1, 2], [1, 1, 5], size=(30, 3))
    dp = rng.normal(size=(30, 3)) * 1e-3
    uv = project_cam(K, np.zeros(5), p)
    uv_c = uv - K[:2, 2]
    d_eq4 = image_displacement(K[0, 0], K[1, 1], uv_c, p[:, 2], dp)
    d_J = np.einsum("nij,nj->ni", projection_jacobian(K, np.zeros(5), p), dp)
    np.testing.assert_allclose(d_eq4, d_J, rtol=1e-10, atol=1e-12)
    # and it predicts the true displacement to first order
    true = project_cam(K, np.zeros(5), p + dp) - uv
    np.testing.assert_allclose(d_eq4, true, atol=2e-3)


def test_look_at_axes():
    R = look_at([4.0, 0, 1.5], [0, 0, 1.5])
    np.testing.assert_allclose(R[:, 2], [-1, 0, 0], atol=1e-12)   # optical axis towards target
    np.testing.assert_allclose(R[:, 1], [0, 0, -1], atol=1e-12)   # image y down = world -z
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_camera_project_world_and_scaled():
    cam = Camera("c", (320, 240), K=K, R_world_cam=look_at([4.0, 0, 1.0], [0, 0, 1.0]),
                 t_world_cam=[4.0, 0, 1.0])
    uv, z = cam.project(np.array([[0.0, 0.0, 1.0]]))
    np.testing.assert_allclose(uv[0], K[:2, 2], atol=1e-9)
    assert z[0] == pytest.approx(4.0)
    half = cam.scaled(0.5)
    uv2, _ = half.project(np.array([[0.1, 0.2, 1.1]]))
    uv1, _ = cam.project(np.array([[0.1, 0.2, 1.1]]))
    np.testing.assert_allclose(uv2[0], 0.5 * (uv1[0] + 0.5) - 0.5, atol=1e-9)
    assert half.size == (160, 120)
