"""The learned barrier h_hat(x, y) of an `nmpc/barrier` message, evaluated in numpy (no torch, no CasADi).

Layout (nmpc_lbf_msgs/msg/BarrierWeights): for each layer in order its weight matrix (out x in,
row-major, torch's nn.Linear layout) then its bias; input (p - input_offset) * input_scale with p
the global position in m; tanh on every hidden layer, linear output; h >= 0 is safe.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np


def n_weights(layer_sizes: Sequence[int]) -> int:
    return sum(n_out * (n_in + 1) for n_in, n_out in zip(layer_sizes[:-1], layer_sizes[1:]))


def evaluate(layer_sizes: Sequence[int], weights: np.ndarray, input_offset: np.ndarray, input_scale: float,
             points: np.ndarray) -> np.ndarray:
    """h_hat at global positions `points` (N, 2), float64 (N,)."""
    sizes = [int(n) for n in layer_sizes]
    if len(sizes) < 2 or sizes[0] != 2 or sizes[-1] != 1:
        raise ValueError(f"layer sizes must go from 2 inputs to 1 output, got {sizes}")
    weights = np.asarray(weights, dtype=np.float64).ravel()
    if weights.size != n_weights(sizes):
        raise ValueError(f"{weights.size} weights for layer sizes {sizes}, expected {n_weights(sizes)}")
    offset = np.asarray(input_offset, dtype=np.float64).ravel()
    if offset.size != 2:
        raise ValueError(f"input_offset must have 2 entries, got {offset.size}")
    a = (np.atleast_2d(np.asarray(points, dtype=np.float64)) - offset) * float(input_scale)
    k = 0
    for layer, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        w = weights[k:k + n_out * n_in].reshape(n_out, n_in)
        k += n_out * n_in
        a = a @ w.T + weights[k:k + n_out]
        k += n_out
        if layer < len(sizes) - 2:
            a = np.tanh(a)
    return a[:, 0]


def evaluate_barrier(barrier, points: np.ndarray) -> np.ndarray:
    """h_hat of a rundata.Barrier at points (N, 2)."""
    return evaluate(barrier.layer_sizes, barrier.weights, barrier.input_offset, barrier.input_scale, points)
