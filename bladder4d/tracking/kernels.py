"""Gaussian kernels on point sets (torch), K(x, y) = exp(-|x - y|^2 / sigma^2), sigma in mm."""

from __future__ import annotations

import torch


def sq_distances(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """(N, M) squared distances between x (N, 3) and y (M, 3), clamped at 0.

    Written as |x|^2 + |y|^2 - 2 x.y (one matmul): several times faster than broadcasting an
    (N, M, 3) difference. Callers centre their coordinates so that the cancellation stays small.
    """
    d = x.pow(2).sum(1)[:, None] + y.pow(2).sum(1)[None, :] - 2.0 * (x @ y.T)
    return d.clamp_min(0.0)


def gaussian(x: torch.Tensor, y: torch.Tensor, sigma: float) -> torch.Tensor:
    """(N, M) Gaussian kernel matrix, exp(-|x_i - y_j|^2 / sigma^2) (Deformetrica's convention).

    Built in one (N, M) buffer, in place (autograd-safe: no in-place step overwrites a value
    a backward needs): on a CPU each fresh (N, M) temporary costs about as much as the
    arithmetic. Round-off can leave |x - y|^2 a hair below 0 for coincident points, which
    moves K by ~1e-7: harmless, so unclamped.
    """
    d = x.pow(2).sum(1)[:, None] + y.pow(2).sum(1)[None, :]
    d.addmm_(x, y.T, alpha=-2.0)
    return d.mul_(-1.0 / sigma**2).exp_()
