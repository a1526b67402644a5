"""slack_qp: the QP solved with its conditions hard, where the multipliers allow it, is the QP with
slacks; and that QP is the one qpOASES (through CasADi) solves."""

from __future__ import annotations

import casadi
import numpy as np
import pytest

from robot_agent import slack_qp
from robot_agent.slack_qp import SlackQp

M, STAGES = 6, 3  # inputs, stages (two blocks of rows: six conditions)


def random_qp(seed: int, lower_shift: float, slack_weight: float = 50.0) -> SlackQp:
    rng = np.random.default_rng(seed)
    root = rng.normal(size=(M, M))
    rows = rng.normal(size=(2 * STAGES, M))
    return SlackQp(
        hess=root @ root.T + 0.5 * np.eye(M),
        grad=rng.normal(size=M),
        rows=rows,
        lower=rng.normal(size=2 * STAGES) + lower_shift,
        du_lower=np.full(M, -1.0),
        du_upper=np.full(M, 1.0),
        slack_weight=slack_weight,
        stages=STAGES,
    )


def qpoases(qp: SlackQp) -> np.ndarray:
    """The QP in z = (du, s), written out here and solved by qpOASES (an independent solver): its du."""
    hess = np.zeros((M + STAGES, M + STAGES))
    hess[:M, :M] = qp.hess
    gradient = np.concatenate([qp.grad, np.full(STAGES, qp.slack_weight)])
    a = np.zeros((len(qp.rows), M + STAGES))
    a[:, :M] = qp.rows
    for r in range(len(qp.rows)):
        a[r, M + r % STAGES] = 1.0  # row r's stage's slack
    lbx = np.concatenate([qp.du_lower, np.zeros(STAGES)])
    ubx = np.concatenate([qp.du_upper, np.full(STAGES, np.inf)])
    sparsity = {"h": casadi.Sparsity.dense(*hess.shape), "a": casadi.Sparsity.dense(*a.shape)}
    options = {"printLevel": "none", "enableRegularisation": True}
    solver = casadi.conic("oracle", "qpoases", sparsity, options)
    out = solver(h=hess, g=gradient, a=a, lba=qp.lower, uba=np.inf, lbx=lbx, ubx=ubx)
    assert solver.stats()["success"]
    return np.asarray(out["x"]).ravel()[:M]


@pytest.mark.parametrize("seed", range(6))
def test_with_loose_conditions_the_hard_qp_is_the_slack_qp(seed):
    qp = random_qp(seed, lower_shift=-1.5)
    du, status = slack_qp.solve(qp)
    assert status == "solved, conditions hard"
    np.testing.assert_allclose(du, qpoases(qp), atol=1e-7)


@pytest.mark.parametrize("seed", range(6))
def test_conditions_no_input_can_keep_take_slack(seed):
    """Conditions beyond what the input bounds reach: the hard QP is infeasible, the slacks take
    the shortfall, and du is the QP's with slacks."""
    qp = random_qp(seed, lower_shift=20.0)
    du, status = slack_qp.solve(qp)
    assert status == "solved"
    np.testing.assert_allclose(du, qpoases(qp), atol=1e-6)


def test_a_cheap_slack_is_taken_though_the_hard_qp_is_feasible():
    """Feasible without slack, but at a cost above the slacks' weight: the multipliers' test sends
    the QP to the whole solve, whose du differs from the hard one's."""
    qp = random_qp(3, lower_shift=0.5, slack_weight=1e-3)
    assert slack_qp._hard(qp) is None
    hard = dict(zip(("du", "multipliers"), _hard_solution(qp)))
    assert np.max(hard["multipliers"][: len(qp.rows)]) > qp.slack_weight  # a condition binds, dearly
    du, status = slack_qp.solve(qp)
    assert status == "solved"
    np.testing.assert_allclose(du, qpoases(qp), atol=1e-5)  # the slacks' regularisation, at a weight this low
    assert np.max(np.abs(du - hard["du"])) > 1e-3


def _hard_solution(qp: SlackQp) -> tuple[np.ndarray, np.ndarray]:
    import quadprog

    constraints = np.vstack([qp.rows, np.eye(M), -np.eye(M)])
    bounds = np.concatenate([qp.lower, qp.du_lower, -qp.du_upper])
    du, _, _, _, multipliers, _ = quadprog.solve_qp(qp.hess, -qp.grad, constraints.T, bounds, 0)
    return du, multipliers


def test_a_stages_conditions_share_its_slack():
    """Two blocks' rows at one stage, each multiplier (0.6) below the slack weight (1) but their sum
    (1.2) above it: the stage's shared slack is cheaper, so the hard solution is not the QP's."""
    qp = SlackQp(
        hess=np.eye(2),
        grad=np.array([0.1, 0.1]),
        rows=np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 1.0], [0.0, 0.0]]),  # rows 0 and 2: stage 0
        lower=np.array([0.5, -1.0, 0.5, -1.0]),
        du_lower=np.full(2, -1.0),
        du_upper=np.full(2, 1.0),
        slack_weight=1.0,
        stages=2,
    )
    assert slack_qp._hard(qp) is None
    du, status = slack_qp.solve(qp)
    assert status == "solved"
    np.testing.assert_allclose(du, [0.4, 0.4], atol=1e-6)  # the slack takes 0.1 of each condition


def test_a_nan_in_a_condition_is_no_solution():
    """quadprog drops a row holding a NaN without a word: the QP is refused before it gets there."""
    qp = random_qp(0, lower_shift=0.5)
    rows = qp.rows.copy()
    rows[0, 0] = np.nan
    bad = SlackQp(qp.hess, qp.grad, rows, qp.lower, qp.du_lower, qp.du_upper, qp.slack_weight, qp.stages)
    assert slack_qp.solve(bad) == (None, "non-finite QP data")


def test_rows_not_in_blocks_of_the_stages_are_refused():
    qp = random_qp(0, lower_shift=0.5)
    with pytest.raises(ValueError, match="not blocks of 3"):
        SlackQp(qp.hess, qp.grad, qp.rows[:-1], qp.lower[:-1], qp.du_lower, qp.du_upper, 1.0, STAGES)
