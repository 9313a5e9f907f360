import numpy as np
import pytest

from mvtrack.rotations import (euler_to_matrix, exp_so3, inv_T, log_so3, make_T, matrix_to_euler,
                               orthonormalize, skew, small_rotation, transform_points)


def test_skew_is_cross(rng):
    w, v = rng.normal(size=3), rng.normal(size=3)
    np.testing.assert_allclose(skew(w) @ v, np.cross(w, v))


def test_exp_log_roundtrip(rng):
    for _ in range(50):
        w = rng.normal(size=3)
        w *= rng.uniform(0, 3.0) / np.linalg.norm(w)
        R = exp_so3(w)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(log_so3(R), w, atol=1e-9)


def test_log_near_pi():
    w = np.array([0.3, -0.5, 0.8])
    w = w / np.linalg.norm(w) * (np.pi - 1e-6)
    np.testing.assert_allclose(exp_so3(log_so3(exp_so3(w))), exp_so3(w), atol=1e-8)


def test_small_rotation_is_first_order_of_exp(rng):
    w = rng.normal(size=3) * 1e-4
    np.testing.assert_allclose(small_rotation(w), exp_so3(w), atol=1e-8)


def test_orthonormalize_projects_to_rotation(rng):
    R = exp_so3(rng.normal(size=3)) + 1e-3 * rng.normal(size=(3, 3))
    Q = orthonormalize(R)
    np.testing.assert_allclose(Q.T @ Q, np.eye(3), atol=1e-12)
    assert np.linalg.det(Q) > 0


def test_transform_chain_cancels(rng):
    T_a_b = make_T(exp_so3(rng.normal(size=3)), rng.normal(size=3))
    T_b_c = make_T(exp_so3(rng.normal(size=3)), rng.normal(size=3))
    p_c = rng.normal(size=(5, 3))
    np.testing.assert_allclose(transform_points(T_a_b @ T_b_c, p_c),
                               transform_points(T_a_b, transform_points(T_b_c, p_c)))
    np.testing.assert_allclose(inv_T(T_a_b) @ T_a_b, np.eye(4), atol=1e-12)


@pytest.mark.parametrize("order", ["zxy", "zyx", "xyz"])
def test_euler_roundtrip(order, rng):
    a = rng.uniform(-1.0, 1.0, 3)
    R = euler_to_matrix(a, order)
    np.testing.assert_allclose(matrix_to_euler(R, order), a, atol=1e-10)


def test_stacked_forms_equal_one_at_a_time(rng):
    """exp_so3, skew and orthonormalize take stacks (..., 3) / (..., 3, 3): each element as alone,
    including the Taylor branch (a zero and a tiny vector) and a half turn."""
    w = rng.normal(size=(2, 4, 3))
    w[0, 0] = 0.0
    w[0, 1] = [1e-10, 0.0, 0.0]
    w[1, 0] *= np.pi / np.linalg.norm(w[1, 0])
    E, K = exp_so3(w), skew(w)
    assert E.shape == K.shape == (2, 4, 3, 3)
    M = E + 1e-3 * rng.normal(size=E.shape)
    Q = orthonormalize(M)
    for i in np.ndindex(2, 4):
        np.testing.assert_array_equal(K[i], skew(w[i]))
        np.testing.assert_allclose(E[i], exp_so3(w[i]), rtol=0, atol=1e-15)
        np.testing.assert_allclose(Q[i], orthonormalize(M[i]), rtol=0, atol=1e-14)
    np.testing.assert_allclose(exp_so3(w[0, 0]), np.eye(3), rtol=0, atol=0)


def test_skew_rejects_wrong_shape():
    with pytest.raises(ValueError, match=r"expected shape \(\.\.\., 3\), got \(4,\)"):
        skew(np.zeros(4))
