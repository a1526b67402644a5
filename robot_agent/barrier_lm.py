"""Levenberg-Marquardt steps for the barrier network, in the kernel (batch x batch) form.

The network has ~2,000 weights and a step sees a batch of a few hundred samples, so the
Gauss-Newton system is solved on the batch side: with J the (B x P) Jacobian of the outputs and r
the residuals, the damped step is  dw = -J^T (J J^T + lambda I)^-1 r.  For a fully connected net
J J^T needs no Jacobian: it is the sum over layers of (D_l D_l^T) * (A_l A_l^T + 1), with A_l a
layer's inputs and D_l d(output)/d(its pre-activations) per sample (elementwise product), and
J^T c is, per layer, (D_l * c)^T A_l and sum(D_l * c).

A step is tried and kept only if it lowers the batch's squared error; lambda falls after a kept
step and rises after a rejected one (at most max_tries tries a step, so a step's cost is bounded).
Measured against 20 Adam steps of 512 samples: docs/decisions.md, "Levenberg-Marquardt".
"""

from __future__ import annotations

from typing import Protocol, Sequence

import numpy as np
import torch
from scipy.linalg import blas, lapack

__all__ = ["LmLayer", "forward_with_inputs", "lm_step", "tanh_"]

#: Damping factors after a kept and after a rejected step, and the bounds of the damping.
_DOWN, _UP = 2.0, 4.0
_MIN_DAMPING, _MAX_DAMPING = 1e-6, 1e6


class LmLayer(Protocol):
    """One linear layer's tensors, updated in place: weight (out x in), bias, weight transposed."""

    weight: torch.Tensor
    bias: torch.Tensor
    weight_t: torch.Tensor


def lm_step(
    layers: Sequence[LmLayer], x: torch.Tensor, labels: torch.Tensor, damping: float, max_tries: int = 4
) -> float:
    """One Levenberg-Marquardt step of the tanh network on a batch (x, labels), in place.

    Returns the damping for the next step. When no try lowers the batch's error the weights are
    left as they were. Call under torch.no_grad().
    """
    out, inputs = forward_with_inputs(layers, x)
    residual = _residual(out, labels)
    error = float(residual @ residual)
    sensitivities = _sensitivities(layers, inputs)
    kernel = _kernel(inputs, sensitivities)
    before = [(layer.weight.clone(), layer.bias.clone()) for layer in layers]
    diagonal = kernel.diagonal().copy()
    for _ in range(max_tries):
        kernel.flat[:: len(kernel) + 1] = diagonal + damping  # J J^T + lambda I, in place
        coefficients = _solve_spd(kernel, residual)
        if coefficients is not None:
            _apply(layers, inputs, sensitivities, torch.from_numpy(coefficients))
            tried = _residual(forward_with_inputs(layers, x)[0], labels)
            if float(tried @ tried) < error:
                return max(damping / _DOWN, _MIN_DAMPING)
            _restore(layers, before)
        damping = min(damping * _UP, _MAX_DAMPING)
    return damping


def _residual(out: torch.Tensor, labels: torch.Tensor) -> np.ndarray:
    """The outputs' (B x 1) errors from the labels, float64: the squared error before and after a
    try is their dot product, one summation order for both."""
    return (out[:, 0] - labels).double().numpy()


def _solve_spd(matrix: np.ndarray, rhs: np.ndarray) -> np.ndarray | None:
    """matrix^-1 rhs for a symmetric positive definite float32 matrix by Cholesky, None where it is not.

    Only the lower triangle is read (the kernel holds only that). LAPACK's spotrf from scipy
    (OpenBLAS), in float32 as the kernel is computed: 0.43 -> 0.21 ms a try for 256 x 256 in the
    controller's loop against float64's dpotrf (torch's cholesky_ex, MKL, took 0.62 on an AMD EPYC).
    The damping keeps the system far from singular (0.025-6.4 over the bench's 954 steps): the same
    tries a step and as many trusted updates as float64 over 16 seeds (docs/decisions.md). Factored in
    a copy: the kernel is Fortran-ordered already, and the next try reuses it."""
    factor, info = lapack.spotrf(matrix, lower=1, clean=0, overwrite_a=0)
    if info != 0:
        return None
    solution, info = lapack.spotrs(factor, rhs.astype(np.float32), lower=1)
    return solution if info == 0 else None


def tanh_(t: torch.Tensor) -> torch.Tensor:
    """tanh in place of a float32 tensor that records no gradient, by numpy: 0.17 ns an element
    where torch's took 2.3 (AMD EPYC, AVX-512), the same function to 1 ulp."""
    view = t.numpy()
    np.tanh(view, out=view)
    return t


def forward_with_inputs(layers: Sequence[LmLayer], x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """The network's outputs (B x 1) and every layer's input (x, then each hidden activation):
    the forward pass a hand-written gradient or Jacobian needs (Adam's _mse_gradient too)."""
    inputs = [x]
    for layer in layers[:-1]:
        x = tanh_(torch.addmm(layer.bias, x, layer.weight_t))
        inputs.append(x)
    last = layers[-1]
    return torch.addmm(last.bias, x, last.weight_t), inputs


def _sensitivities(layers: Sequence[LmLayer], inputs: list[torch.Tensor]) -> list[torch.Tensor]:
    """Per layer, d(output)/d(its pre-activation) for every sample, (B x out)."""
    result: list[torch.Tensor] = [torch.empty(0)] * len(layers)
    d = torch.ones(len(inputs[0]), 1)
    for i in range(len(layers) - 1, -1, -1):
        result[i] = d
        if i:
            d = torch.ops.aten.tanh_backward(torch.mm(d, layers[i].weight), inputs[i])  # * (1 - a^2)
    return result


def _kernel(inputs: list[torch.Tensor], sensitivities: list[torch.Tensor]) -> np.ndarray:
    """J J^T (B x B, float32, Fortran order), its lower triangle only (the upper is 0): sum over
    layers of (D D^T) * (A A^T + 1). Each Gram matrix by BLAS's ssyrk, which computes one
    triangle: the same float32 sums as the full product's there (bit for bit on the bench's
    batches), 0.52 -> 0.44 ms a kernel of 256 samples."""
    n = len(inputs[0])
    kernel = torch.zeros(n, n).t()  # Fortran order, as ssyrk's results: elementwise on like strides
    for a, d in zip(inputs, sensitivities):
        kernel.addcmul_(_lower_gram(d), _lower_gram(a).add_(1.0))
    return kernel.numpy()


def _lower_gram(t: torch.Tensor) -> torch.Tensor:
    """The lower triangle of t t^T for a C-ordered (B x k) float32 t, Fortran-ordered (B x B):
    t's buffer read as its Fortran-ordered transpose, no copy."""
    return torch.from_numpy(blas.ssyrk(1.0, t.numpy().T, trans=1, lower=1))


def _apply(
    layers: Sequence[LmLayer], inputs: list[torch.Tensor], sensitivities: list[torch.Tensor], c: torch.Tensor
) -> None:
    """w -= J^T c, layer by layer: (D * c)^T A for the weight, sum(D * c) for the bias."""
    for layer, a, d in zip(layers, inputs, sensitivities):
        dc = d * c[:, None]
        layer.weight.sub_(torch.mm(dc.t(), a))
        layer.bias.sub_(dc.sum(0))


def _restore(layers: Sequence[LmLayer], weights: list[tuple[torch.Tensor, torch.Tensor]]) -> None:
    for layer, (weight, bias) in zip(layers, weights):
        layer.weight.copy_(weight)
        layer.bias.copy_(bias)
