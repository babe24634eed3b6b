"""Gaussian kernels on point sets (torch), K(x, y) = exp(-|x - y|^2 / sigma^2), sigma in mm."""

from __future__ import annotations

import math

import torch


def _expanded_sq_distances(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """|x_i|^2 + |y_j|^2 - 2 x_i.y_j (N, M), built in one buffer in place (autograd-safe): on a
    CPU each fresh (N, M) temporary costs about as much as the arithmetic. Round-off can leave
    it a hair below 0 for coincident points."""
    d = x.pow(2).sum(1)[:, None] + y.pow(2).sum(1)[None, :]
    return d.addmm_(x, y.T, alpha=-2.0)


def thin_matmul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a @ b for a large matrix a (n, m) and a thin one b (m, k), k <= ~9 (momenta, points,
    varifold tensors against a kernel matrix), in the form that the CPU's GEMM runs fast.

    MKL's float32 GEMM is slow on these shapes as written: measured on one core, a 1594^2
    kernel matrix times (1594, 3) takes 3.1 ms, its transpose 8.0 ms, against 0.9 ms as
    three matrix-vector products and 0.6 ms as (b^T a^T)^T when a is a transposed view; the
    same order of gains on 1594 x 310 and 4300^2. Same numbers up to summation order.
    """
    if a.device.type != "cpu":
        return a @ b
    if not a.T.is_contiguous() and b.shape[1] <= 3:
        return torch.stack([a.mv(column) for column in b.T], 1)
    return (b.T @ a.T).T


def symmetric_matmul(s: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """s @ b for a symmetric s (n, n) (a kernel matrix of one point set, or a sum of such
    and its transpose) and a thin b (n, k): taken as s^T @ b, whose transpose s is the
    contiguous matrix, so that :func:`thin_matmul` runs it as (b^T s)^T, several times
    faster than s @ b on a CPU at these shapes (one core: 338^2 times (338, 3) 28 against
    143 us, 1088^2 217 against 1204 us). Same numbers up to summation order."""
    return thin_matmul(s.T, b)


def sq_distances(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """(N, M) squared distances between x (N, 3) and y (M, 3), clamped at 0.

    Written as |x|^2 + |y|^2 - 2 x.y (one matmul): several times faster than broadcasting an
    (N, M, 3) difference. Callers centre their coordinates so that the cancellation stays small.
    """
    return _expanded_sq_distances(x, y).clamp_min(0.0)


# exp of arguments below this is < 1e-13: set to it, since the vectorised exp of CPUs takes
# its slow path on underflowing arguments (10x the time on a kernel matrix of far pairs)
_EXP_FLOOR = -30.0
_LOG2_E = 1.0 / math.log(2.0)


def _exponent_factors(x: torch.Tensor, y: torch.Tensor,
                      sigma: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, 5) and (M, 5) factors whose product is the kernel's exponent in base 2,
    -|x_i - y_j|^2 log2(e) / sigma^2: [2 x / sigma^2, -|x|^2 / sigma^2, -1 / sigma^2] and
    [y, 1, |y|^2], times log2 e."""
    inv = _LOG2_E / sigma**2
    ones = x.new_ones((len(x), 1))
    left = torch.cat([x * (2 * inv), -inv * x.pow(2).sum(1, keepdim=True), -inv * ones], 1)
    right = torch.cat([y, y.new_ones((len(y), 1)), y.pow(2).sum(1, keepdim=True)], 1)
    return left, right


def gaussian(x: torch.Tensor, y: torch.Tensor, sigma: float) -> torch.Tensor:
    """(N, M) Gaussian kernel matrix, exp(-|x_i - y_j|^2 / sigma^2) (Deformetrica's convention).

    The exponent is one matmul of the augmented coordinates (:func:`_exponent_factors`; no
    (N, M) temporaries besides the result), taken in base 2: torch's exp2 is 2.5x faster
    than its exp on a CPU, and the exp is a third of the kernel's time. Entries below
    exp(-30) ~ 1e-13 are 1e-13. Round-off: a distance a hair below 0 moves K by ~1e-7; the
    exponent's by ~1e-5 relative at most.
    """
    left, right = _exponent_factors(x, y, sigma)
    return (left @ right.T).clamp_(min=_EXP_FLOOR * _LOG2_E).exp2_()


# A large kernel product is built and applied in blocks of rows of about BLOCK_ENTRIES
# entries (1 MiB of float32), so that each block stays in the CPU's cache from its exponent
# to its product: the whole matrix of a large organ's contour (2,650 cells a side, 28 MB)
# goes through memory three times, which takes longer than the arithmetic. Measured with
# scripts/bench_kernels.py on one core: 1.5-2.1x faster at 2,200-2,650 cells a side, 1.2x at
# 1,500, nothing below; so matrices under BLOCKED_FROM entries (1,450 a side) stay whole.
BLOCK_ENTRIES = 1 << 18
BLOCKED_FROM = 1 << 21


def gaussian_product(x: torch.Tensor, y: torch.Tensor, values: torch.Tensor,
                     sigma: float) -> torch.Tensor:
    """K(x, y) @ values, (N, k) for x (N, 3), y (M, 3), values (M, k), with the Gaussian kernel
    of :func:`gaussian`. On a CPU, from :data:`BLOCKED_FROM` entries, the (N, M) matrix is
    never held whole: it is made and used :data:`BLOCK_ENTRIES` at a time (the product of the
    whole matrix up to the summation order; tested). For forward passes (the custom autograd
    functions): no graph is recorded."""
    if x.device.type != "cpu" or len(x) * len(y) < BLOCKED_FROM:
        return thin_matmul(gaussian(x, y, sigma), values)
    left, right = _exponent_factors(x, y, sigma)
    rows = max(BLOCK_ENTRIES // len(y), 1)
    out = values.new_empty((len(x), values.shape[1]))
    with torch.no_grad():
        for start in range(0, len(x), rows):
            block = (left[start : start + rows] @ right.T).clamp_(min=_EXP_FLOOR * _LOG2_E)
            out[start : start + rows] = thin_matmul(block.exp2_(), values)
    return out
