"""The damped increment solve."""

from __future__ import annotations

import numpy as np
import pytest

from mvtrack.solver import SolverOptions, solve_increment


def spd(n, rng, cond=100.0):
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    ev = np.geomspace(1.0, cond, n)
    return Q @ np.diag(ev) @ Q.T


def test_well_conditioned_system_is_solved(rng):
    n = 12
    H = spd(n, rng) * 1e5
    x = rng.normal(size=n)
    g = H @ x
    is_trans = np.arange(n) < 3
    sol = solve_increment(H, g, is_trans, SolverOptions(lm_lambda=0.0, prior_rel=1e-9), check=True)
    assert sol.ok and not sol.flags
    np.testing.assert_allclose(sol.delta, x, rtol=1e-5, atol=1e-5 * np.abs(x).max())
    # with the default damping: exactly the damped normal equations
    d = solve_increment(H, g, is_trans).delta
    o = SolverOptions()
    mu = o.prior_rel * np.where(is_trans, np.diag(H)[:3].mean(), np.diag(H)[3:].mean())
    np.testing.assert_allclose(d, np.linalg.solve(H + np.diag(o.lm_lambda * np.diag(H) + mu), g), rtol=1e-9)
    assert sol.n_observed == n and sol.cond_data < 1e3
    assert sol.predicted_decrease > 0


def test_unseen_columns_keep_their_pose(rng):
    """Columns with zero rows get exactly zero increment; the rest is unaffected."""
    n = 15
    H = np.zeros((n, n))
    seen = np.r_[0:6, 9:12]
    A = spd(len(seen), rng) * 1e4
    H[np.ix_(seen, seen)] = A
    g = np.zeros(n)
    g[seen] = rng.normal(size=len(seen)) * 1e3
    sol = solve_increment(H, g, np.arange(n) < 3, SolverOptions(lm_lambda=0.0, prior_rel=1e-9), check=True)
    assert sol.ok
    unseen = np.setdiff1d(np.arange(n), seen)
    assert np.all(sol.delta[unseen] == 0.0)
    assert "unobserved" in sol.flags and sol.n_observed == len(seen)
    np.testing.assert_allclose(sol.delta[seen], np.linalg.solve(A, g[seen]), rtol=1e-5)


def test_all_zero_system_gives_zero_increment():
    sol = solve_increment(np.zeros((6, 6)), np.zeros(6), np.arange(6) < 3, check=True)
    assert sol.ok and np.all(sol.delta == 0.0)


def test_degenerate_direction_stays_bounded_and_is_flagged(rng):
    """A rank-deficient data matrix (single-view depth ambiguity): flagged, step bounded by the prior."""
    n = 6
    J = rng.normal(size=(200, n))
    J[:, 2] = J[:, 0] + 1e-6 * rng.normal(size=200)  # two columns indistinguishable
    H = J.T @ J
    g = J.T @ rng.normal(size=200)
    sol = solve_increment(H, g, np.arange(n) < 3, check=True)
    assert "ill_conditioned" in sol.flags
    assert np.abs(sol.delta).max() < 100.0 and np.all(np.isfinite(sol.delta))


def test_nonfinite_input_is_rejected():
    H = np.eye(4)
    H[1, 1] = np.nan
    sol = solve_increment(H, np.ones(4), np.zeros(4, bool))
    assert not sol.ok and "nonfinite" in sol.flags and np.all(sol.delta == 0)


def test_solution_is_scale_invariant(rng):
    n = 9
    H = spd(n, rng, 1e4)
    g = rng.normal(size=n)
    a = solve_increment(H, g, np.arange(n) < 3).delta
    b = solve_increment(H * 1e7, g * 1e7, np.arange(n) < 3).delta
    np.testing.assert_allclose(a, b, rtol=1e-9)


def test_more_damping_shortens_the_step(rng):
    n = 8
    H = spd(n, rng, 1e3)
    g = rng.normal(size=n)
    a = solve_increment(H, g, np.zeros(n, bool), SolverOptions(lm_lambda=0.0)).delta
    b = solve_increment(H, g, np.zeros(n, bool), SolverOptions(lm_lambda=1.0)).delta
    assert np.linalg.norm(b) < np.linalg.norm(a)


def test_the_lapack_solve_equals_scipys_cho_solve_bit_for_bit(rng):
    """solver._cholesky_solve calls potrf/potrs directly: the values of scipy's cho_solve(cho_factor)."""
    from scipy.linalg import LinAlgError, cho_factor, cho_solve

    from mvtrack.solver import _cholesky_solve

    for n in (1, 6, 39):
        A = spd(n, rng, cond=1e6) * 10.0 ** rng.uniform(-3, 6)
        g = rng.normal(size=n)
        A0, g0 = A.copy(), g.copy()
        got = _cholesky_solve(A, g)
        assert np.array_equal(got, cho_solve(cho_factor(A, check_finite=False), g, check_finite=False))
        assert np.array_equal(A, A0) and np.array_equal(g, g0)   # the inputs are left as they were
    with pytest.raises(LinAlgError, match="2-th leading minor not positive definite"):
        _cholesky_solve(np.diag([1.0, -1.0, 2.0]), np.ones(3))
