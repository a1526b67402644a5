"""The CasADi barrier equals the torch network it was exported from: value and gradient wrt p."""

import casadi
import numpy as np
import pytest
import torch

from robot_agent.barrier_export import (
    PAPER_LAYER_SIZES,
    BarrierSnapshot,
    barrier_parameters,
    casadi_barrier,
    evaluate_snapshot,
    n_parameters,
)


def torch_network(layer_sizes, seed):
    torch.manual_seed(seed)
    layers = []
    for i, (n_in, n_out) in enumerate(zip(layer_sizes[:-1], layer_sizes[1:])):
        layers.append(torch.nn.Linear(n_in, n_out, dtype=torch.float64))
        if i < len(layer_sizes) - 2:
            layers.append(torch.nn.Tanh())
    net = torch.nn.Sequential(*layers)
    with torch.no_grad():
        for prm in net.parameters():
            prm.normal_(0.0, 0.8)  # larger than the default init, so tanh saturates somewhere
    return net


def snapshot_of(net, layer_sizes, offset, scale):
    weights = np.concatenate(
        [t.detach().numpy().ravel() for m in net if isinstance(m, torch.nn.Linear) for t in (m.weight, m.bias)]
    )
    return BarrierSnapshot(tuple(layer_sizes), weights, np.asarray(offset, float), float(scale), 0.0)


def test_n_parameters_counts_weights_biases_and_transform():
    assert n_parameters((2, 3, 1)) == (3 * 2 + 3) + (1 * 3 + 1) + 3
    assert (
        n_parameters(PAPER_LAYER_SIZES)
        == 2 * 32 + 32 + 32 * 32 + 32 + 32 * 16 + 16 + 16 * 16 + 16 + 16 * 8 + 8 + 8 + 1 + 3
    )


@pytest.mark.parametrize("layer_sizes", [PAPER_LAYER_SIZES, (2, 5, 1), (2, 1)])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_casadi_value_and_gradient_equal_torch(layer_sizes, seed):
    rng = np.random.default_rng(seed)
    net = torch_network(layer_sizes, seed)
    offset, scale = rng.normal(size=2), rng.uniform(0.3, 2.0)
    params = barrier_parameters(snapshot_of(net, layer_sizes, offset, scale))
    assert params.shape == (n_parameters(layer_sizes),)

    h_hat = casadi_barrier(layer_sizes)
    assert h_hat.name() == "h_hat"
    p = casadi.MX.sym("p", 2)
    w = casadi.MX.sym("w", params.size)
    value_and_gradient = casadi.Function("vg", [p, w], [h_hat(p, w), casadi.gradient(h_hat(p, w), p)])

    points = rng.uniform(-3.0, 3.0, size=(20, 2))
    x = torch.tensor(points, requires_grad=True)
    h_torch = net((x - torch.tensor(offset)) * scale)[:, 0]
    (grad_torch,) = torch.autograd.grad(h_torch.sum(), x)
    for i, point in enumerate(points):
        h, g = value_and_gradient(point, params)
        np.testing.assert_allclose(float(h), h_torch[i].item(), rtol=0, atol=1e-6)
        np.testing.assert_allclose(np.asarray(g).ravel(), grad_torch[i].numpy(), rtol=0, atol=1e-6)
    np.testing.assert_allclose(
        evaluate_snapshot(snapshot_of(net, layer_sizes, offset, scale), points), h_torch.detach().numpy(), atol=1e-9
    )


def test_function_is_mx_and_cached():
    h_hat = casadi_barrier()
    assert h_hat.is_a("MXFunction")
    assert casadi_barrier(list(PAPER_LAYER_SIZES)) is h_hat
    assert h_hat.size_in(0) == (2, 1) and h_hat.size_in(1) == (n_parameters(PAPER_LAYER_SIZES), 1)
    assert h_hat.size_out(0) == (1, 1)


def test_wrong_weight_count_is_an_error():
    bad = BarrierSnapshot((2, 3, 1), np.zeros(5), np.zeros(2), 1.0, 0.0)
    with pytest.raises(ValueError, match="weights"):
        barrier_parameters(bad)
