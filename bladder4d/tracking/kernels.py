"""Gaussian kernels on point sets (torch), K(x, y) = exp(-|x - y|^2 / sigma^2), sigma in mm."""

from __future__ import annotations

import torch


def _expanded_sq_distances(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """|x_i|^2 + |y_j|^2 - 2 x_i.y_j (N, M), built in one buffer in place (autograd-safe): on a
    CPU each fresh (N, M) temporary costs about as much as the arithmetic. Round-off can leave
    it a hair below 0 for coincident points."""
    d = x.pow(2).sum(1)[:, None] + y.pow(2).sum(1)[None, :]
    return d.addmm_(x, y.T, alpha=-2.0)


def sq_distances(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """(N, M) squared distances between x (N, 3) and y (M, 3), clamped at 0.

    Written as |x|^2 + |y|^2 - 2 x.y (one matmul): several times faster than broadcasting an
    (N, M, 3) difference. Callers centre their coordinates so that the cancellation stays small.
    """
    return _expanded_sq_distances(x, y).clamp_min(0.0)


# exp of arguments below this is < 1e-13: set to it, since the vectorised exp of CPUs takes
# its slow path on underflowing arguments (10x the time on a kernel matrix of far pairs)
_EXP_FLOOR = -30.0


def gaussian(x: torch.Tensor, y: torch.Tensor, sigma: float) -> torch.Tensor:
    """(N, M) Gaussian kernel matrix, exp(-|x_i - y_j|^2 / sigma^2) (Deformetrica's convention),
    in the distances' buffer; entries below exp(-30) ~ 1e-13 are 1e-13. A distance a hair
    below 0 (round-off) moves K by ~1e-7."""
    return _expanded_sq_distances(x, y).mul_(-1.0 / sigma**2).clamp_(min=_EXP_FLOOR).exp_()
