"""Online barrier learning on a synthetic scan of a known circle, trust, and export equality."""

import numpy as np
import pytest
import torch

from robot_agent.barrier import BarrierLearner, BarrierSettings
from robot_agent.barrier_export import barrier_parameters, casadi_barrier, evaluate_snapshot
from robot_agent.observation import Pose, Scan
from robot_agent.sampling import SamplingSettings, sample_scan

CENTER, RADIUS = np.array([1.2, 0.5]), 0.25
POSE = Pose(0.5, 0.5, 0.4, stamp=2.0)  # 0.7 m from the circle's centre; its near face 0.45 m away


def circle_scan(pose, center=CENTER, radius=RADIUS, rays=360):
    """Exact ranges of a 360-ray LiDAR at pose seeing one circle; +inf elsewhere."""
    angles = -np.pi + 2 * np.pi / rays * np.arange(rays)
    d = np.stack([np.cos(angles + pose.theta), np.sin(angles + pose.theta)], axis=1)
    oc = center - [pose.x, pose.y]
    b = d @ oc
    disc = b * b - (oc @ oc - radius**2)
    t = b - np.sqrt(np.maximum(disc, 0.0))
    ranges = np.where((disc >= 0) & (t > 0), t, np.inf)
    return Scan(ranges, -np.pi, 2 * np.pi / rays, 0.12, 3.5, stamp=pose.stamp)


#: Optimizer steps of a start-up update, per optimizer (the settings' defaults).
STARTUP_STEPS = {"adam": 20, "lm": 5}


@pytest.fixture(scope="module", params=sorted(STARTUP_STEPS))
def trained(request):
    torch.set_num_threads(1)
    samples = sample_scan(circle_scan(POSE), POSE, SamplingSettings())
    learner = BarrierLearner(BarrierSettings(optimizer=request.param))
    calls = 0
    while not learner.ready and calls < 100:
        stats = learner.update(samples, stamp=POSE.stamp)
        calls += 1
    return learner, samples, stats


@pytest.mark.parametrize("optimizer", sorted(STARTUP_STEPS))
def test_cold_start_is_not_trusted(optimizer):
    samples = sample_scan(circle_scan(POSE), POSE, SamplingSettings())
    learner = BarrierLearner(BarrierSettings(optimizer=optimizer))
    stats = learner.update(samples)
    assert not learner.ready and not stats.trusted and stats.epochs == STARTUP_STEPS[optimizer]


def test_start_up_ends_trusted_and_learns_the_circle(trained):
    learner, samples, stats = trained
    assert learner.ready and learner.trusted and stats.trusted
    s = learner.settings
    assert stats.deep_false_safe_rate <= s.max_false_safe_rate
    assert stats.deep_false_safe_rate_near <= s.max_false_safe_rate_near
    startup = STARTUP_STEPS[s.optimizer]
    assert learner.epochs_to_ready == learner.epochs_total and learner.epochs_total % startup == 0
    # the seen half of the obstacle and its surface are unsafe (within delta of the seen face)
    toward = (CENTER - [POSE.x, POSE.y]) / np.linalg.norm(CENTER - [POSE.x, POSE.y])
    normal = np.array([-toward[1], toward[0]])
    face = CENTER - RADIUS * toward
    inside = [
        face,
        face + 0.05 * toward,
        face + 0.1 * toward,
        face + 0.1 * toward + 0.1 * normal,
        CENTER - 0.1 * normal,
    ]
    assert np.all(learner.value(np.array(inside)) < 0)
    # clearly free space (>= 0.4 m from the obstacle, inside the sampled disc) is safe, the robot too
    free = np.array([[POSE.x, POSE.y], [0.0, 0.5], [0.5, 1.2], [0.5, -0.2], [0.9, -0.4], [1.3, 1.3]])
    assert np.all(learner.value(free) > 0)


def test_a_network_calling_everything_safe_is_not_trusted_despite_high_accuracy(trained):
    _, samples, _ = trained
    learner = BarrierLearner(BarrierSettings())
    with torch.no_grad():
        last = learner.net.linears[-1]
        last.weight.zero_()
        last.bias.fill_(0.5)
    stats = learner.assess(samples)
    assert stats.accuracy > 0.9  # most samples are safe, so the sign is mostly right ...
    assert stats.false_safe_rate == 1.0 and stats.deep_false_safe_rate == 1.0  # ... yet every unsafe one is missed
    assert not stats.trusted


def test_snapshot_exports_to_casadi_equal_to_the_learner(trained):
    learner, _, _ = trained
    snapshot = learner.snapshot()
    assert snapshot.stamp == POSE.stamp
    np.testing.assert_allclose(snapshot.input_offset, [POSE.x, POSE.y])  # centred on the robot
    params = barrier_parameters(snapshot)
    h_hat = casadi_barrier(snapshot.layer_sizes)
    points = np.random.default_rng(0).uniform(-1.0, 2.0, size=(50, 2))
    expected = learner.value(points)
    via_casadi = np.array([float(h_hat(p, params)) for p in points])
    np.testing.assert_allclose(via_casadi, expected, atol=1e-5)
    np.testing.assert_allclose(evaluate_snapshot(snapshot, points), expected, atol=1e-5)


def test_recentring_keeps_the_function(trained):
    learner, samples, _ = trained
    clone = BarrierLearner(learner.settings)
    clone.net.load_state_dict(learner.net.state_dict())
    clone._offset = learner.snapshot().input_offset
    points = np.random.default_rng(1).uniform(-1.0, 2.0, size=(50, 2))
    before = clone.value(points)
    clone._recenter(np.array([0.9, -0.3]))
    np.testing.assert_allclose(clone.snapshot().input_offset, [0.9, -0.3])
    np.testing.assert_allclose(clone.value(points), before, atol=1e-5)


def test_updates_are_reproducible_with_a_seed():
    samples = sample_scan(circle_scan(POSE), POSE, SamplingSettings())
    a, b = BarrierLearner(BarrierSettings(seed=3)), BarrierLearner(BarrierSettings(seed=3))
    for _ in range(2):
        a.update(samples)
        b.update(samples)
    np.testing.assert_array_equal(a.snapshot().weights, b.snapshot().weights)


def test_full_batch_mode_trains_on_the_newest_scan():
    samples = sample_scan(circle_scan(POSE), POSE, SamplingSettings())
    learner = BarrierLearner(BarrierSettings(batching="full", startup_epochs_per_call=5))
    first = learner.update(samples)
    second = learner.update(samples)
    assert first.epochs == 5 and second.loss < first.loss


def test_an_empty_scan_is_an_error_not_a_crash():
    empty = sample_scan(Scan(np.full(8, np.nan), 0.0, np.pi / 4, 0.12, 3.5, stamp=0.0), POSE)
    with pytest.raises(ValueError, match="no samples"):
        BarrierLearner().update(empty)


def test_bad_settings_are_errors():
    with pytest.raises(ValueError, match="batching"):
        BarrierSettings(batching="stochastic")
    with pytest.raises(ValueError):
        BarrierSettings(layer_sizes=(3, 8, 1))


# -- learning only what the scan changes (BarrierSettings.fit_check) -------------------------------


def ready_learner(sampling: SamplingSettings = SamplingSettings(), **settings):
    samples = sample_scan(circle_scan(POSE), POSE, sampling)
    learner = BarrierLearner(BarrierSettings(**settings))
    for _ in range(100):
        if learner.ready:
            break
        learner.update(samples, stamp=POSE.stamp)
    assert learner.ready and learner.trusted
    return learner, samples


def test_a_network_that_fits_the_scan_is_checked_not_trained():
    learner, samples = ready_learner()
    weights, epochs = learner.snapshot().weights, learner.epochs_total
    stats = learner.update(samples, stamp=POSE.stamp + 0.05)
    assert stats.skipped and stats.epochs == 0 and stats.trusted and learner.trusted
    assert learner.epochs_total == epochs
    np.testing.assert_array_equal(learner.snapshot().weights, weights)
    s = learner.settings
    assert stats.deep_false_safe_rate <= s.fit_tolerance * s.max_false_safe_rate
    # checked against the new scan, so the barrier counts as fresh; the trained stamp stays
    assert learner.snapshot().stamp == POSE.stamp + 0.05 and learner.trained_stamp == POSE.stamp


def test_a_network_that_does_not_fit_the_scan_is_trained():
    learner, _ = ready_learner()
    moved = Pose(POSE.x, POSE.y, POSE.theta, stamp=POSE.stamp + 0.05)
    # a new obstacle 0.55 m to the robot's left, where the network has learned free space
    scan = circle_scan(moved, center=np.array([0.5, 1.05]), radius=0.2)
    stats = learner.update(sample_scan(scan, moved, SamplingSettings()), stamp=moved.stamp)
    assert not stats.skipped and stats.epochs > 0
    assert learner.trained_stamp == learner.snapshot().stamp == moved.stamp


def test_never_more_skipped_updates_in_a_row_than_the_cap_and_every_update_is_fresh():
    # Adam: after its training update the network fits the same scan again (the pattern below)
    learner, samples = ready_learner(max_skipped_updates=2, optimizer="adam")
    skipped = []
    for k in range(1, 10):
        stamp = POSE.stamp + 0.05 * k
        skipped.append(learner.update(samples, stamp=stamp).skipped)
        assert learner.snapshot().stamp == stamp  # the barrier in use is never older than this scan
        assert stamp - learner.trained_stamp <= 0.05 * 2 + 1e-9  # trained at least every 3rd scan
    assert skipped == [True, True, False] * 3


def test_fit_check_off_trains_every_scan_and_the_paper_never_skips():
    learner, samples = ready_learner(fit_check=False)
    stats = [learner.update(samples, stamp=POSE.stamp + 0.05 * k) for k in range(1, 4)]
    assert all(not s.skipped and s.epochs > 0 for s in stats)
    from robot_agent.methods import method_settings

    paper = method_settings("paper").barrier
    assert paper.batching == "full" and not paper.fit_check


def test_skipped_updates_keep_the_controller_barrier_within_two_periods():
    from benchmarks.controller import generate_sequence
    from robot_agent.controller import Controller
    from robot_agent.settings import ControllerSettings

    sequence = generate_sequence(90)
    controller = Controller(ControllerSettings(), sequence.goal)
    ages, skips = [], 0
    for scan, pose in zip(sequence.scans, sequence.poses):
        d = controller.step(scan, pose).diagnostics
        controller.learn()
        skips += bool(controller.learner.last_stats.skipped)
        if d.phase == "navigating":
            ages.append(d.barrier_age_s)
    assert skips > 0 and ages
    assert max(ages) <= 2 * controller.settings.nmpc.dt + 1e-9


def test_the_fit_check_on_partly_labelled_samples_decides_as_on_fully_labelled_ones():
    # the check labels only the unsafe samples (from the returns that can make one unsafe) and its
    # random share; the decision and the figures are those of the check on every label
    import copy

    learner, _ = ready_learner()
    decisions = []
    for dx, dy, center in ((0.0, 0.0, CENTER), (0.03, 0.01, CENTER), (0.1, -0.05, CENTER), (0.0, 0.0, [0.5, 1.05])):
        pose = Pose(POSE.x + dx, POSE.y + dy, POSE.theta, stamp=POSE.stamp)
        scan = circle_scan(pose, center=np.asarray(center))
        full = sample_scan(scan, pose, SamplingSettings())
        full.labels  # noqa: B018 -- every label computed up front
        part = sample_scan(scan, pose, SamplingSettings())
        rng = copy.deepcopy(learner._check_rng)
        on_full = learner._check_fit(full)
        learner._check_rng = rng
        on_part = learner._check_fit(part)
        assert (on_full is None) == (on_part is None)
        if on_full is not None:
            rates = ("false_safe_rate", "false_safe_rate_near", "deep_false_safe_rate", "deep_false_safe_rate_near")
            for name in rates:
                assert getattr(on_part, name) == getattr(on_full, name)
            assert on_part.loss == pytest.approx(on_full.loss, abs=1e-9)
            assert on_part.accuracy == on_full.accuracy
        decisions.append(on_full is not None)
    assert decisions[0] and not decisions[-1]  # both outcomes were compared


def test_a_skipped_scan_is_labelled_in_full_and_replayed():
    learner, _ = ready_learner()
    fresh = sample_scan(circle_scan(POSE), POSE, SamplingSettings())
    assert learner.update(fresh, stamp=POSE.stamp + 0.05).skipped
    assert fresh._labeler._labels is not None
    assert len(learner._replay[-1]) == len(fresh)


def test_the_snapshot_is_exported_again_only_when_the_weights_change():
    learner, samples = ready_learner()
    first = learner.snapshot()
    assert learner.update(samples, stamp=POSE.stamp + 0.05).skipped
    second = learner.snapshot()
    assert second.weights is first.weights and second.stamp == POSE.stamp + 0.05
    with torch.no_grad():
        learner.net.linears[-1].bias.add_(0.1)  # changed from outside: seen
    assert learner.snapshot().weights[-1] == pytest.approx(first.weights[-1] + 0.1, abs=1e-6)


def test_the_gradient_by_hand_is_autograd_s():
    from robot_agent.barrier import _mse_gradient

    learner, samples = ready_learner()
    rng = np.random.default_rng(2)
    idx = rng.integers(len(samples), size=512)
    x = learner._inputs(torch.as_tensor(samples.points[idx], dtype=torch.float32))
    labels = torch.as_tensor(samples.labels[idx], dtype=torch.float32)
    with torch.no_grad():
        _mse_gradient(learner._layers, x, labels)
    by_hand = learner._grad.clone()
    params = list(learner.net.parameters())
    for p in params:
        p.grad = None
    loss = ((learner.net(x) - labels) ** 2).mean()
    expected = torch.cat([g.reshape(-1) for g in torch.autograd.grad(loss, params)])
    # atol: the hand-written pass takes numpy's tanh, autograd torch's (within 1 ulp of each other)
    np.testing.assert_allclose(by_hand.numpy(), expected.numpy(), rtol=1e-4, atol=1e-6)


def test_loss_is_estimated_from_safe_samples_even_where_the_unsafe_ones_fill_the_judge():
    """With more unsafe samples than eval_samples the judge still takes eval_samples / 8 safe ones:
    the loss stays an estimate of the whole scan's (one safe sample standing for 16,000 put it off
    by a factor of 4), and the false-safe rates stay exact."""
    learner, samples = ready_learner(SamplingSettings(ray_stride=1), eval_samples=512)
    assert int((samples.labels < 0).sum()) > 512
    h = learner.value(samples.points)
    loss = float(np.mean((h - samples.labels) ** 2))
    unsafe = samples.labels < 0
    for _ in range(5):
        stats = learner.assess(samples)
        assert 0.75 * loss < stats.loss < 1.25 * loss
        assert stats.false_safe_rate == np.count_nonzero(h[unsafe] >= 0) / unsafe.sum()


def test_trust_and_the_false_safe_rates_do_not_depend_on_how_many_safe_samples_are_judged():
    """eval_samples only sets how many safe samples estimate the loss: every unsafe sample is judged,
    so two learners that differ in it alone train, trust and rate alike, scan after scan."""
    learners = [BarrierLearner(BarrierSettings(eval_samples=n)) for n in (64, 4096)]
    kinds = set()
    for k in range(12):
        pose = Pose(0.5 + 0.02 * k, 0.5 - 0.01 * k, 0.4, stamp=2.0 + 0.05 * k)
        samples = sample_scan(circle_scan(pose), pose, SamplingSettings())
        few, many = (learner.update(samples) for learner in learners)
        assert (few.trusted, few.skipped, few.epochs) == (many.trusted, many.skipped, many.epochs)
        assert few.false_safe_rate == pytest.approx(many.false_safe_rate, abs=1e-9)
        assert few.deep_false_safe_rate_near == pytest.approx(many.deep_false_safe_rate_near, abs=1e-9)
        np.testing.assert_array_equal(learners[0].snapshot().weights, learners[1].snapshot().weights)
        kinds.add((few.trusted, few.skipped))
    assert kinds == {(False, False), (True, False), (True, True)}  # untrusted, trained and skipped updates
