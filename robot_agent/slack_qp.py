"""The real-time iteration's QP: inputs under soft stage conditions, solved by quadprog.

    min  0.5 du' H du + g' du + w * sum_k s_k
    s.t. rows du + s_{stage(row)} >= lower,  s >= 0,  lo <= du <= hi

Every condition row of stage k (the barrier's and each track's) shares the stage's slack s_k, as
in the NLP. The slacks' cost is an exact L1 penalty, so the QP is solved first without them (the
conditions hard, a QP in du alone): where that one is feasible and, per stage, its conditions'
multipliers sum to at most w, the same du with s = 0 satisfies the whole QP's optimality
conditions (the slack bounds take w minus that sum), so it is the whole QP's solution. Otherwise
the whole QP is solved, its slacks' diagonal regularised (the dual active set needs a positive
definite Hessian). On 957 QPs of bench controller's sequences 820 ended after the first solve;
the steps equal qpOASES's to 3e-10 (docs/decisions.md, "quadprog for the QP, its conditions hard
first").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import quadprog

__all__ = ["SLACK_REGULARIZATION", "SlackQp", "solve"]

#: On the slacks' diagonal in the whole QP: their cost is linear (1e-9 made some QPs fail to factor).
SLACK_REGULARIZATION = 1e-6


@dataclass(frozen=True)
class SlackQp:
    """The QP's data; rows are stacked in blocks of `stages` (row r belongs to stage r % stages)."""

    hess: np.ndarray  # (m, m) positive definite, m = len(du)
    grad: np.ndarray  # (m,)
    rows: np.ndarray  # (blocks * stages, m)
    lower: np.ndarray  # (blocks * stages,)
    du_lower: np.ndarray  # (m,)
    du_upper: np.ndarray  # (m,)
    slack_weight: float
    stages: int

    def __post_init__(self) -> None:
        if len(self.rows) % self.stages or len(self.lower) != len(self.rows):
            raise ValueError(f"{len(self.rows)} condition rows, {len(self.lower)} bounds: not blocks of {self.stages}")

    def finite(self) -> bool:
        """Every number finite: quadprog would drop a condition row holding a NaN, silently."""
        data = (self.hess, self.grad, self.rows, self.lower, self.du_lower, self.du_upper)
        return all(bool(np.all(np.isfinite(a))) for a in data) and bool(np.isfinite(self.slack_weight))


def solve(qp: SlackQp) -> tuple[np.ndarray | None, str]:
    """(du, status): the QP's optimal du, or (None, why) where its data are not finite or quadprog
    finds no solution."""
    if not qp.finite():
        return None, "non-finite QP data"
    hard = _hard(qp)
    if hard is not None:
        return hard, "solved, conditions hard"
    try:
        z = _whole(qp)
    except ValueError as error:  # "constraints are inconsistent, no solution", "... not positive definite"
        return None, str(error)
    return z[: len(qp.grad)], "solved"


def _hard(qp: SlackQp) -> np.ndarray | None:
    """The QP without slacks, where its solution is the whole QP's (the multipliers' test above)."""
    try:
        du, multipliers = _quadprog(qp.hess, qp.grad, qp.rows, qp.lower, qp.du_lower, qp.du_upper)
    except ValueError:  # infeasible without slack
        return None
    per_stage = multipliers[: len(qp.rows)].reshape(-1, qp.stages).sum(0)
    return du if np.all(per_stage <= qp.slack_weight) else None


def _whole(qp: SlackQp) -> np.ndarray:
    """The QP in z = (du, s), solved: its z. Raises ValueError where quadprog finds no solution."""
    m, n = len(qp.grad), qp.stages
    hess = np.zeros((m + n, m + n))
    hess[:m, :m] = qp.hess
    hess[m:, m:] = SLACK_REGULARIZATION * np.eye(n)
    grad = np.concatenate([qp.grad, np.full(n, qp.slack_weight)])
    rows = np.hstack([qp.rows, np.tile(np.eye(n), (len(qp.rows) // n, 1))])
    lower = np.concatenate([qp.du_lower, np.zeros(n)])
    upper = np.concatenate([qp.du_upper, np.full(n, np.inf)])
    return _quadprog(hess, grad, rows, qp.lower, lower, upper)[0]


def _quadprog(
    hess: np.ndarray, grad: np.ndarray, rows: np.ndarray, lower: np.ndarray, z_lower: np.ndarray, z_upper: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """argmin 0.5 z' H z + g' z  s.t.  rows z >= lower, z_lower <= z <= z_upper (infinite upper bounds
    dropped), by quadprog (C' z >= b, C' stacked by rows): (z, the constraints' multipliers, rows'
    first). Raises ValueError where it finds no solution."""
    n = len(grad)
    finite_upper = np.isfinite(z_upper)
    constraints = np.vstack([rows, np.eye(n), -np.eye(n)[finite_upper]])
    bounds = np.concatenate([lower, z_lower, -z_upper[finite_upper]])
    z, _, _, _, multipliers, _ = quadprog.solve_qp(hess, -grad, constraints.T, bounds, 0)
    return z, multipliers
