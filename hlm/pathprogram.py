"""The per-path convex program in cvxpy: the independent cross-check of `synthesis.solve_path`.

For a fixed path: minimise sum w_c (p_c - phat_c) s.t. sum log p_c >= log tau and
phat_c <= p_c <= u_c, with u_c = phat_c for pinned subtasks (exhausted, no slack allowed)
and 1 otherwise. It is built once per path length with cvxpy Parameters and is DPP, so a
re-solve only re-binds data. The planner does not use it (the closed form is exact and far
faster); tests and the benchmark compare the two. cvxpy is imported on construction only, so
importing `hlm` never loads it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, NamedTuple


class ConvexSolution(NamedTuple):
    probabilities: tuple[float, ...]
    cost: float


class PathProgram:
    """One cvxpy problem for paths of `length` subtasks."""

    def __init__(self, length: int) -> None:
        import cvxpy

        # cvxpy's partial annotations do not cover its atoms; treat it as untyped.
        cp: Any = cvxpy
        self._cp = cp
        self.length = length
        self._p = cp.Variable(length)
        self._p_hat = cp.Parameter(length, nonneg=True)
        self._upper = cp.Parameter(length, nonneg=True)
        self._weights = cp.Parameter(length, nonneg=True)
        self._log_tau = cp.Parameter(nonpos=True)
        # w . phat is a constant; leaving it out keeps the objective parameter-affine (DPP).
        self.problem = cp.Problem(
            cp.Minimize(self._weights @ self._p),
            [cp.sum(cp.log(self._p)) >= self._log_tau, self._p >= self._p_hat, self._p <= self._upper],
        )
        if not self.problem.is_dpp():
            msg = "the per-path program must be DPP"
            raise AssertionError(msg)

    def solve(self, p_hat: Sequence[float], weights: Sequence[float], threshold: float) -> ConvexSolution | None:
        """Weights of inf pin p to phat; None when infeasible."""
        if len(p_hat) != self.length or len(weights) != self.length:
            msg = f"expected {self.length} subtasks, got {len(p_hat)} estimates and {len(weights)} weights"
            raise ValueError(msg)
        if threshold <= 0.0:
            return ConvexSolution(tuple(p_hat), 0.0)
        pinned = [math.isinf(w) for w in weights]
        self._p_hat.value = list(p_hat)
        self._upper.value = [p if pin else 1.0 for p, pin in zip(p_hat, pinned, strict=True)]
        self._weights.value = [0.0 if pin else w for w, pin in zip(weights, pinned, strict=True)]
        self._log_tau.value = math.log(threshold)
        cp = self._cp
        self.problem.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
        if self.problem.status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
            return None
        if self.problem.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
            msg = f"cvxpy: per-path program ended {self.problem.status}"
            raise RuntimeError(msg)
        p = [float(min(u, max(lo, float(v)))) for v, lo, u in zip(self._p.value, p_hat, self._upper.value, strict=True)]
        cost = math.fsum(w * (pi - lo) for w, pi, lo, pin in zip(weights, p, p_hat, pinned, strict=True) if not pin)
        return ConvexSolution(tuple(p), cost)
