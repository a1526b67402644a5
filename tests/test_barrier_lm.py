"""Levenberg-Marquardt steps of the barrier network (robot_agent.barrier_lm) and the learner with them."""

from pathlib import Path

import numpy as np
import torch
from test_barrier import CENTER, POSE, RADIUS, circle_scan

from robot_agent import barrier_lm
from robot_agent.barrier import BarrierLearner, BarrierSettings
from robot_agent.sampling import SamplingSettings, sample_scan


def batch(learner, samples, size=256, seed=3):
    idx = np.random.default_rng(seed).integers(len(samples), size=size)
    x = learner._inputs(torch.as_tensor(samples.points[idx], dtype=torch.float32))
    return x, torch.as_tensor(samples.labels[idx], dtype=torch.float32)


def squared_error(learner, x, labels):
    with torch.no_grad():
        return float(((learner.net(x) - labels) ** 2).sum())


def test_the_kernel_is_the_jacobian_times_its_transpose():
    """J J^T's lower triangle from the layers' Gram matrices equals the one from autograd's Jacobian
    of the outputs; the upper triangle, which the Cholesky factor never reads, is left 0."""
    torch.manual_seed(0)
    learner = BarrierLearner(BarrierSettings())
    x = torch.rand(40, 2) * 2 - 1
    with torch.no_grad():
        _, inputs = barrier_lm.forward_with_inputs(learner._layers, x)
        kernel = barrier_lm._kernel(inputs, barrier_lm._sensitivities(learner._layers, inputs))
    params = list(learner.net.parameters())
    out = learner.net(x)
    rows = [
        torch.cat([g.reshape(-1) for g in torch.autograd.grad(out[i], params, retain_graph=True)]) for i in range(40)
    ]
    jacobian = torch.stack(rows).double()
    np.testing.assert_allclose(kernel, np.tril((jacobian @ jacobian.T).numpy()), rtol=1e-4, atol=1e-5)
    assert kernel.flags.f_contiguous and not np.triu(kernel, 1).any()


def test_the_damped_system_is_solved_by_cholesky_and_an_indefinite_one_is_refused():
    rng = np.random.default_rng(5)
    jacobian = rng.normal(size=(40, 90))
    matrix, rhs = (jacobian @ jacobian.T + 0.1 * np.eye(40)).astype(np.float32), rng.normal(size=40)
    solution = barrier_lm._solve_spd(matrix, rhs)
    assert solution.dtype == np.float32  # the kernel's precision: the damping keeps it well conditioned
    np.testing.assert_allclose(solution, np.linalg.solve(matrix.astype(np.float64), rhs), rtol=1e-4, atol=1e-6)
    before = matrix.copy()
    barrier_lm._solve_spd(matrix, rhs)
    np.testing.assert_array_equal(matrix, before)  # the kernel is reused by the next try
    np.testing.assert_array_equal(barrier_lm._solve_spd(np.tril(matrix), rhs), barrier_lm._solve_spd(matrix, rhs))
    matrix[0, 0] = -1.0
    assert barrier_lm._solve_spd(matrix, rhs) is None


def test_numpys_tanh_in_place_is_torchs_within_an_ulp():
    x = torch.randn(300, 40) * 3
    expected = torch.tanh(x)
    result = barrier_lm.tanh_(x)
    assert result is x
    np.testing.assert_allclose(x.numpy(), expected.numpy(), rtol=0, atol=1.2e-7)


def test_the_step_applies_minus_j_transpose_c():
    """_apply moves the flat weights by -J^T c (autograd's Jacobian), the update of the solved system."""
    learner = BarrierLearner(BarrierSettings())
    x = torch.rand(30, 2) * 2 - 1
    c = torch.randn(30) * 1e-3
    params = list(learner.net.parameters())
    out = learner.net(x)
    rows = [
        torch.cat([g.reshape(-1) for g in torch.autograd.grad(out[i], params, retain_graph=True)]) for i in range(30)
    ]
    expected = learner.net.flat_weights() - (torch.stack(rows).T.double() @ c.double()).numpy()
    with torch.no_grad():
        _, inputs = barrier_lm.forward_with_inputs(learner._layers, x)
        barrier_lm._apply(learner._layers, inputs, barrier_lm._sensitivities(learner._layers, inputs), c)
    np.testing.assert_allclose(learner.net.flat_weights(), expected, rtol=1e-5, atol=1e-6)


def test_a_step_lowers_the_batch_error_and_eases_the_damping():
    samples = sample_scan(circle_scan(POSE), POSE, SamplingSettings(ray_stride=1))
    learner = BarrierLearner(BarrierSettings())
    learner._recenter(samples.origin)
    x, labels = batch(learner, samples)
    before = squared_error(learner, x, labels)
    with torch.no_grad():
        damping = barrier_lm.lm_step(learner._layers, x, labels, 0.1)
        assert squared_error(learner, x, labels) < before and damping == 0.05
        for _ in range(4):
            damping = barrier_lm.lm_step(learner._layers, x, labels, damping)
    assert squared_error(learner, x, labels) < 0.1 * before


def test_a_step_that_cannot_lower_the_error_leaves_the_weights_and_raises_the_damping():
    """Labels equal to the network's outputs: no step lowers a zero error, so every try is undone."""
    learner = BarrierLearner(BarrierSettings())
    x = torch.rand(64, 2) * 2 - 1
    with torch.no_grad():
        labels = barrier_lm.forward_with_inputs(learner._layers, x)[0][:, 0].clone()  # the step's own forward
    weights = learner.net.flat_weights()
    with torch.no_grad():
        damping = barrier_lm.lm_step(learner._layers, x, labels, 0.1, max_tries=3)
    np.testing.assert_array_equal(learner.net.flat_weights(), weights)
    assert damping == 0.1 * 4**3


def test_the_lm_learner_ends_start_up_trusted_in_fewer_updates_than_adam():
    samples = sample_scan(circle_scan(POSE), POSE, SamplingSettings())
    calls = {}
    for optimizer in ("adam", "lm"):
        learner = BarrierLearner(BarrierSettings(optimizer=optimizer))
        calls[optimizer] = 0
        while not learner.ready and calls[optimizer] < 100:
            stats = learner.update(samples, stamp=POSE.stamp)
            calls[optimizer] += 1
        assert learner.ready and stats.trusted, optimizer
    assert stats.epochs == 5 and learner.epochs_total == 5 * calls["lm"]
    assert calls["lm"] < calls["adam"], calls
    # the seen face of the obstacle is unsafe, the robot's place and free space safe
    toward = (CENTER - [POSE.x, POSE.y]) / np.linalg.norm(CENTER - [POSE.x, POSE.y])
    face = CENTER - RADIUS * toward
    assert np.all(learner.value(np.array([face, face + 0.05 * toward])) < 0)
    assert np.all(learner.value(np.array([[POSE.x, POSE.y], [0.0, 0.5], [0.5, 1.2]])) > 0)


def ready_learner():
    """An "lm" learner past start-up on circle_scan(POSE), without the fit check (every update trains),
    and the samples of a scan 5 cm further on."""
    samples = sample_scan(circle_scan(POSE), POSE, SamplingSettings())
    learner = BarrierLearner(BarrierSettings(fit_check=False))
    for _ in range(20):
        learner.update(samples, stamp=POSE.stamp)
        if learner.ready:
            break
    assert learner.ready
    moved = POSE.__class__(POSE.x + 0.05, POSE.y, POSE.theta, stamp=POSE.stamp + 0.2)
    return learner, sample_scan(circle_scan(moved), moved, SamplingSettings())


def judged(learner, on=None):
    """A list that gets the epochs of each of the learner's judgements (and `on`, if given, the
    samples each judged)."""
    calls, judge = [], learner._judge

    def spy(samples, epochs):
        calls.append(epochs)
        if on is not None:
            on.append(samples)
        return judge(samples, epochs)

    learner._judge = spy
    return calls


def test_a_ready_update_whose_first_step_leaves_it_trusted_takes_no_second():
    learner, moved = ready_learner()
    calls = judged(learner)
    stats = learner.update(moved)
    assert stats.trusted and stats.epochs == 1 and calls == [1]


def test_a_ready_update_left_untrusted_by_its_first_step_takes_the_second_and_is_judged_again():
    """A circle appears where free space was, and no false safe is allowed: one step leaves some."""
    learner, _ = ready_learner()
    learner.settings = BarrierSettings(fit_check=False, max_false_safe_rate=0.0, max_false_safe_rate_near=0.0)
    on = []
    calls = judged(learner, on)
    weights = learner.net.flat_weights()
    stats = learner.update(sample_scan(circle_scan(POSE, center=np.array([0.5, 1.0]), radius=0.15), POSE))
    assert calls == [1, 2] and stats.epochs == 2 and learner.epochs_total >= 2
    assert on[0] is on[1]  # both judgements on the samples chosen once for the update
    assert not np.array_equal(learner.net.flat_weights(), weights)


def test_lm_updates_are_reproducible_with_a_seed():
    samples = sample_scan(circle_scan(POSE), POSE, SamplingSettings())
    weights = []
    for _ in range(2):
        learner = BarrierLearner(BarrierSettings(optimizer="lm", seed=4))
        for _ in range(3):
            learner.update(samples, stamp=POSE.stamp)
        weights.append(learner.net.flat_weights())
    np.testing.assert_array_equal(weights[0], weights[1])


def test_levenberg_marquardt_never_builds_adam():
    """Adam's constructor imports torch's compiler stack (1.7 s, 70 MB, 117,000 objects for the
    collector); an "lm" learner is made and trained without it. A fresh interpreter: other tests
    build Adam learners."""
    import subprocess
    import sys

    script = (
        "import sys\n"
        "from test_barrier import POSE, circle_scan\n"
        "from robot_agent.barrier import BarrierLearner, BarrierSettings\n"
        "from robot_agent.sampling import sample_scan\n"
        "learner = BarrierLearner(BarrierSettings(optimizer='lm'))\n"
        "for _ in range(3):\n"
        "    learner.update(sample_scan(circle_scan(POSE), POSE))\n"
        "assert learner.epochs_total > 0\n"
        "assert 'torch._dynamo' not in sys.modules, 'Adam was built'\n"
    )
    tests = str(Path(__file__).parent)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300, cwd=tests)
    assert done.returncode == 0, done.stderr[-2000:]
