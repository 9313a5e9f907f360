"""Damped least squares for the motion increment (paper eq. 12), with conditioning checks.

Pure math; no I/O. The stacked system of all views arrives as its normal
equations ``H Phi = g`` (:class:`mvtrack.equations.NormalEquations`). The
increment solves::

    (H + lambda diag(H) + diag(mu)) Phi = g

* ``lambda diag(H)``: Levenberg-Marquardt (Marquardt) damping, scale-free,
  shortens the step along weakly determined directions;
* ``mu``: a prior towards the zero increment, so that a column with no data
  (a part no camera sees) or a degenerate direction keeps its pose instead of
  exploding. ``mu`` is relative to the mean data diagonal of the columns of the
  same kind (translations in m, rotations in rad), so it is independent of the
  image contrast and the number of pixels; a column without data gets exactly
  zero increment (its rows and right-hand side are zero).

Conditioning is measured on the Jacobi-scaled matrices (unit diagonal), the
data alone (``cond_data``: large for a single view's depth ambiguity) and the
damped system actually solved (``cond``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import LinAlgError
from scipy.linalg.lapack import dpotrf, dpotrs

#: Marquardt damping: fraction of each diagonal entry added to it.
LM_LAMBDA = 1e-3
#: Prior towards zero increment, relative to the mean data diagonal of the column's kind.
PRIOR_REL = 1e-5
#: Absolute floor of the prior (normal-matrix units) so an all-zero system stays solvable.
PRIOR_FLOOR = 1e-9
#: A column whose data diagonal is below this fraction of its kind's mean counts as unobserved.
UNOBSERVED_REL = 1e-8
#: Condition number (Jacobi-scaled) of the damped system above which the solve is not trusted.
MAX_COND = 1e10
#: Condition number of the data alone above which the frame is flagged ``ill_conditioned``.
ILL_COND_DATA = 1e7


@dataclass(frozen=True)
class SolverOptions:
    """Damping of the increment solve (see module docstring)."""

    lm_lambda: float = LM_LAMBDA
    prior_rel: float = PRIOR_REL
    max_cond: float = MAX_COND
    ill_cond_data: float = ILL_COND_DATA


@dataclass
class Solution:
    """Result of one solve.

    Attributes:
        delta: (n,) increment (zeros if the solve failed).
        ok: False if the system could not be solved (non-finite, singular or
            its damped condition number over ``max_cond``).
        cond: condition number of the damped, Jacobi-scaled system (NaN if not checked).
        cond_data: condition number of the data over observed columns (NaN if not checked).
        n_observed: columns with data.
        predicted_decrease: ``delta . g`` model decrease of the cost (>= 0).
        flags: short words (``nonfinite``, ``singular``, ``ill_conditioned``, ``unobserved``).
    """

    delta: np.ndarray
    ok: bool
    cond: float = float("nan")
    cond_data: float = float("nan")
    n_observed: int = 0
    predicted_decrease: float = 0.0
    flags: list = field(default_factory=list)


def kind_scale(H: np.ndarray, is_trans: np.ndarray) -> np.ndarray:
    """(n,) mean positive data diagonal over the columns of each column's kind (0 if none)."""
    d = np.diag(H)
    out = np.zeros_like(d)
    for kind in (True, False):
        sel = is_trans == kind
        obs = d[sel][d[sel] > 0]
        out[sel] = float(obs.mean()) if obs.size else 0.0
    return out


def prior_diagonal(H: np.ndarray, is_trans: np.ndarray, prior_rel: float = PRIOR_REL) -> np.ndarray:
    """(n,) prior weights: ``prior_rel`` times the mean data diagonal of each column's kind."""
    return np.maximum(prior_rel * kind_scale(H, is_trans), PRIOR_FLOOR)


def _scaled_cond(A: np.ndarray) -> float:
    d = np.sqrt(np.diag(A))
    S = A / np.outer(d, d)
    ev = np.linalg.eigvalsh(S)
    if ev[0] <= 0:
        return float("inf")
    return float(ev[-1] / ev[0])


def _cholesky_solve(A: np.ndarray, g: np.ndarray) -> np.ndarray:
    """(n,) solution of the symmetric positive definite system ``A x = g`` (A (n, n)).

    LAPACK's potrf and potrs as ``scipy.linalg.cho_solve(cho_factor(A), g)`` calls them (the same
    values bit for bit) without their argument checks, which cost as much as the solve at n = 39.

    Raises:
        LinAlgError: ``A`` is not positive definite.
    """
    c, info = dpotrf(A, lower=False, clean=False, overwrite_a=False)
    if info > 0:
        raise LinAlgError(f"{info}-th leading minor not positive definite")
    if info < 0:
        raise ValueError(f"LAPACK potrf: illegal value in argument {-info}")
    x, info = dpotrs(c, g, lower=False, overwrite_b=False)
    if info != 0:
        raise ValueError(f"LAPACK potrs: illegal value in argument {-info}")
    return x


def solve_increment(H: np.ndarray, g: np.ndarray, is_trans: np.ndarray,
                    options: SolverOptions = SolverOptions(), check: bool = False,
                    extra_damping: float = 0.0) -> Solution:
    """Solve the damped normal equations for the increment.

    Args:
        H: (n, n) symmetric normal matrix (all views and terms).
        g: (n,) right-hand side.
        is_trans: (n,) bool, translation columns (m) vs rotations (rad).
        options: damping.
        check: also compute the condition numbers (an eigen-decomposition).
        extra_damping: added to ``lm_lambda`` (for step rejection / retries).

    Returns:
        :class:`Solution`.
    """
    n = len(g)
    flags: list[str] = []
    if not (np.all(np.isfinite(H)) and np.all(np.isfinite(g))):
        return Solution(np.zeros(n), False, flags=["nonfinite"])
    d = np.diag(H).copy()
    scale = kind_scale(H, is_trans)
    mu = np.maximum(options.prior_rel * scale, PRIOR_FLOOR)
    observed = d > UNOBSERVED_REL * scale
    n_obs = int(observed.sum())
    if n_obs < n:
        flags.append("unobserved")
    A = H.copy()
    A[np.diag_indices(n)] += (options.lm_lambda + extra_damping) * d + mu
    try:
        delta = _cholesky_solve(A, g)
    except LinAlgError:
        return Solution(np.zeros(n), False, n_observed=n_obs, flags=flags + ["singular"])
    if not np.all(np.isfinite(delta)):
        return Solution(np.zeros(n), False, n_observed=n_obs, flags=flags + ["nonfinite"])
    cond = cond_data = float("nan")
    ok = True
    if check:
        cond, cond_data, cflags = conditioning(H, A, observed, options)
        flags += cflags
        ok = "singular" not in cflags
    return Solution(delta, ok, cond, cond_data, n_obs, float(delta @ g), flags)


def conditioning(H: np.ndarray, A: np.ndarray, observed: np.ndarray,
                 options: SolverOptions = SolverOptions()) -> tuple[float, float, list]:
    """Condition numbers (Jacobi-scaled) of the damped system ``A`` and of the data ``H``
    over its ``observed`` columns, and the flags they raise."""
    flags = []
    cond = _scaled_cond(A)
    cond_data = float("nan")
    if observed.any():
        idx = np.flatnonzero(observed)
        cond_data = _scaled_cond(H[np.ix_(idx, idx)])
    if not cond <= options.max_cond:
        flags.append("singular")
    if not cond_data <= options.ill_cond_data:
        flags.append("ill_conditioned")
    return cond, cond_data, flags


def check_system(H: np.ndarray, is_trans: np.ndarray, options: SolverOptions = SolverOptions()) -> tuple[float, float, list]:
    """:func:`conditioning` of the system :func:`solve_increment` would solve for ``H``."""
    d = np.diag(H)
    scale = kind_scale(H, is_trans)
    mu = np.maximum(options.prior_rel * scale, PRIOR_FLOOR)
    A = H.copy()
    A[np.diag_indices(len(d))] += options.lm_lambda * d + mu
    return conditioning(H, A, d > UNOBSERVED_REL * scale, options)
