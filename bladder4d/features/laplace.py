"""Laplace's equation between two Dirichlet boundaries, solved to a residual tolerance.

Solvers are small functions in :data:`SOLVERS`: ``cg`` (conjugate gradients on the free voxels,
the default: the operator is symmetric positive definite) and ``jacobi`` (the plain fixed-sweep
baseline of the authors' code, written with conv3d, kept for the benchmark).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from bladder4d.features.stencils import laplacian, neighbour_sum, neighbour_sum_conv3d, weights


@dataclass
class LaplaceResult:
    h: torch.Tensor          # (X, Y, Z) solution, fixed voxels keep their values
    iterations: int
    residual: float          # ||b - A h|| / ||b|| on the free voxels


class _Operator:
    """A x = -Laplacian(x) on the free voxels (fixed voxels read as 0): SPD.

    Written into preallocated buffers (in-place slice adds): the CG hot loop then allocates
    nothing, which on a CPU is most of the time of the naive slice expression.
    """

    def __init__(self, free: torch.Tensor, spacing):
        self.free = free
        self.w = weights(spacing)
        self.diag = 2 * sum(self.w)
        self.out = torch.zeros_like(free)
        self.tmp = torch.empty_like(free[1:-1, 1:-1, 1:-1])

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        inner = self.out[1:-1, 1:-1, 1:-1]
        torch.mul(x[1:-1, 1:-1, 1:-1], self.diag, out=inner)
        for d, w in enumerate(self.w):
            ahead = [slice(1, -1)] * 3
            behind = [slice(1, -1)] * 3
            ahead[d], behind[d] = slice(2, None), slice(None, -2)
            torch.add(x[tuple(ahead)], x[tuple(behind)], out=self.tmp)
            inner.sub_(self.tmp, alpha=w)
        return self.out.mul_(self.free)


def cg(fixed: torch.Tensor, values: torch.Tensor, spacing, init: torch.Tensor, tol: float,
       max_iter: int) -> LaplaceResult:
    """Conjugate gradients for the free voxels; ``fixed`` (bool) voxels keep ``values``.

    The grid's outer faces must be fixed (the caller pads). Stops at ||r|| / ||b|| < tol.
    """
    free = (~fixed).to(init.dtype)
    operator = _Operator(free, spacing)
    boundary = values * fixed.to(init.dtype)
    b = torch.zeros_like(init)
    b[1:-1, 1:-1, 1:-1] = neighbour_sum(boundary, spacing)
    b *= free
    x = init * free
    r = b - operator(x)
    p = r.clone()
    rr = torch.dot(r.flatten(), r.flatten())
    bnorm = float(torch.linalg.vector_norm(b)) or 1.0
    it = 0
    while it < max_iter and float(rr.sqrt()) / bnorm > tol:
        ap = operator(p)
        alpha = rr / torch.dot(p.flatten(), ap.flatten())
        x.add_(p * alpha)
        r.sub_(ap * alpha)
        rr_new = torch.dot(r.flatten(), r.flatten())
        p.mul_(rr_new / rr).add_(r)
        rr = rr_new
        it += 1
    # the recursive residual drifts in float32: report the true one
    true = b - operator(x)
    return LaplaceResult(x + boundary, it, float(torch.linalg.vector_norm(true)) / bnorm)


def jacobi(fixed: torch.Tensor, values: torch.Tensor, spacing, init: torch.Tensor, tol: float,
           max_iter: int) -> LaplaceResult:
    """Plain Jacobi sweeps with the conv3d stencil (the baseline; slow by design)."""
    free = ~fixed
    diag = 2 * sum(weights(spacing))
    h = torch.where(fixed, values, init)
    b = torch.zeros_like(h)
    res = float("inf")
    it = 0
    while it < max_iter:
        new = h.clone()
        new[1:-1, 1:-1, 1:-1] = neighbour_sum_conv3d(h, spacing) / diag
        h = torch.where(free, new, h)
        it += 1
        if it % 50 == 0 or it == max_iter:
            lap = torch.zeros_like(h)
            lap[1:-1, 1:-1, 1:-1] = laplacian(h, spacing)
            b[1:-1, 1:-1, 1:-1] = neighbour_sum(values * fixed, spacing)
            res = float(torch.linalg.vector_norm(lap * free)) / (
                float(torch.linalg.vector_norm(b * free)) or 1.0)
            if res < tol:
                break
    return LaplaceResult(h, it, res)


SOLVERS = {"cg": cg, "jacobi": jacobi}


def solve_laplace(fixed, values, spacing, init, tol=1e-4, max_iter=20000, method="cg"):
    """Solve Delta h = 0 on the free voxels with h = values on ``fixed`` (see :data:`SOLVERS`)."""
    return SOLVERS[method](fixed, values, spacing, init, tol, max_iter)
