"""Laplace's equation between two Dirichlet boundaries, solved to a residual tolerance.

Solvers are small functions in :data:`SOLVERS`: ``multigrid`` (the default: conjugate
gradients preconditioned by a geometric multigrid V-cycle; a few iterations whatever the shell's
width), ``cg`` (plain conjugate gradients on the free voxels: the operator is symmetric positive
definite) and ``jacobi`` (the plain fixed-sweep baseline of the authors' code, written with
conv3d, kept for the benchmark).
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


class _Level:
    """One grid of the V-cycle: its free mask, operator, Jacobi step and work buffers."""

    def __init__(self, free: torch.Tensor, spacing, omega: float):
        self.free = free
        self.operator = _Operator(free, spacing)
        self.step = omega / (2 * sum(weights(spacing)))
        self.x = torch.empty_like(free)       # this level's correction
        self.tmp = torch.empty_like(free)     # residuals and the prolonged coarse correction
        self.rhs = torch.empty_like(free)     # the residual restricted onto this level


class Multigrid:
    """A symmetric V-cycle for A = -Laplacian on the free voxels (homogeneous Dirichlet on the
    fixed ones), used as a CG preconditioner.

    Vertex-centred coarsening of odd grids (fine 2i -> coarse i; coarse voxels are free where
    their fine twin is, the faces fixed), full-weighting restriction R = P^T / 8 and trilinear
    prolongation P written as shifted slices, the coarse operator rediscretised at twice the
    spacing, ``sweeps`` damped-Jacobi sweeps before and after (symmetric, so M is SPD for CG),
    and 20 sweeps on the coarsest grid. A grid with an even size is not coarsened further
    (:func:`multigrid_size` gives sizes that halve all the way). Every level works in
    preallocated buffers: a fresh 8 MB tensor per operation costs about as much as the
    operation itself on a CPU.
    """

    def __init__(self, free: torch.Tensor, spacing, sweeps: int = 1, omega: float = 0.8,
                 smallest: int = 9):
        self.sweeps = sweeps
        spacing = tuple(float(d) for d in spacing)
        self.levels = [_Level(free, spacing, omega)]
        while min(free.shape) >= 2 * smallest - 1 and all(n % 2 for n in free.shape):
            free = free[::2, ::2, ::2].clone()
            free[[0, -1]] = free[:, [0, -1]] = free[:, :, [0, -1]] = 0
            spacing = tuple(2 * d for d in spacing)
            self.levels.append(_Level(free, spacing, omega))
        # the intermediate shapes of the axis-by-axis transfers between level i and i + 1
        self.transfers = []
        for fine, coarse in zip(self.levels[:-1], self.levels[1:], strict=True):
            f, c = fine.free.shape, coarse.free.shape
            self.transfers.append((
                [fine.free.new_empty(s) for s in ((c[0], f[1], f[2]), (c[0], c[1], f[2]))],
                [fine.free.new_empty(s) for s in ((f[0], c[1], c[2]), (f[0], f[1], c[2]))]))

    def __call__(self, r: torch.Tensor) -> torch.Tensor:
        """M^-1 r (a level-0 buffer: valid until the next call)."""
        return self._cycle(r, 0)

    def _smooth(self, level: _Level, r: torch.Tensor, sweeps: int) -> None:
        for _ in range(sweeps):  # in place; r and A x vanish on fixed voxels, so x stays masked
            torch.sub(r, level.operator(level.x), out=level.tmp)
            level.x.add_(level.tmp, alpha=level.step)

    def _cycle(self, r: torch.Tensor, index: int) -> torch.Tensor:
        """One V-cycle from x = 0 for a residual ``r`` that vanishes on the fixed voxels."""
        level = self.levels[index]
        torch.mul(r, level.step, out=level.x)    # the first sweep from x = 0
        if index == len(self.levels) - 1:
            self._smooth(level, r, 19)
            return level.x
        self._smooth(level, r, self.sweeps - 1)
        coarse = self.levels[index + 1]
        restrict_tmp, prolong_tmp = self.transfers[index]
        torch.sub(r, level.operator(level.x), out=level.tmp)
        _restrict(level.tmp, [*restrict_tmp, coarse.rhs]).mul_(coarse.free)
        _prolong(self._cycle(coarse.rhs, index + 1), [*prolong_tmp, level.tmp])
        level.x.addcmul_(level.tmp, level.free)
        self._smooth(level, r, self.sweeps)
        return level.x


def multigrid_size(n: int, coarsest: int = 17) -> int:
    """The smallest grid size >= n that coarsens by halving down to <= ``coarsest`` voxels:
    n' = m 2^K + 1 with m + 1 <= coarsest (at most ~12 % larger). Working grids are padded to
    it; an arbitrary size would stop the V-cycle at the first even size (a 127 grid at 64^3,
    where 20 smoothing sweeps leave most of the error) and double the CG iterations."""
    k = 0
    while (n - 1) / 2**k > coarsest - 1:
        k += 1
    return -(-(n - 1) // 2**k) * 2**k + 1


def _restrict(fine: torch.Tensor, out: list[torch.Tensor]) -> torch.Tensor:
    """Full weighting (1/4, 1/2, 1/4 along each axis) from an odd grid n to (n + 1) / 2, one
    axis at a time into the three ``out`` buffers (the last is the coarse grid)."""
    for axis, coarse in enumerate(out):
        f, c = fine.movedim(axis, 0), coarse.movedim(axis, 0)
        torch.mul(f[0::2], 0.5, out=c)
        odd = f[1::2]
        c[:-1].add_(odd, alpha=0.25)
        c[1:].add_(odd, alpha=0.25)
        fine = coarse
    return fine


def _prolong(coarse: torch.Tensor, out: list[torch.Tensor]) -> torch.Tensor:
    """Trilinear interpolation from (n + 1) / 2 back to the odd grid n (the transpose of
    :func:`_restrict`, times 8), one axis at a time into the ``out`` buffers (the last is the
    fine grid)."""
    for axis, fine in enumerate(out):
        c, f = coarse.movedim(axis, 0), fine.movedim(axis, 0)
        f[0::2] = c
        torch.add(c[:-1], c[1:], out=f[1::2]).mul_(0.5)
        coarse = fine
    return coarse


def _pcg(fixed, values, spacing, init, tol, max_iter, preconditioner) -> LaplaceResult:
    """Preconditioned conjugate gradients for the free voxels; ``fixed`` (bool) voxels keep
    ``values``. The grid's outer faces must be fixed (the caller pads). Stops at
    ||r|| / ||b|| < tol (the true residual is reported)."""
    free = (~fixed).to(init.dtype)
    operator = _Operator(free, spacing)
    boundary = values * fixed.to(init.dtype)
    # b = the fixed neighbours' pull on the free voxels; boundary vanishes on the free
    # voxels, so that A boundary is exactly -b there (one pass in place, no temporaries)
    b = operator(boundary).neg()
    precondition = preconditioner(free) if preconditioner else None
    x = init * free
    r = b - operator(x)
    z = precondition(r) if precondition else r
    p = z.clone()
    rz = torch.dot(r.flatten(), z.flatten())
    bnorm = float(torch.linalg.vector_norm(b)) or 1.0
    it = 0
    while it < max_iter and float(torch.linalg.vector_norm(r)) / bnorm > tol:
        ap = operator(p)
        alpha = rz / torch.dot(p.flatten(), ap.flatten())
        x.addcmul_(p, alpha)                      # in place (no temporaries, no sync)
        r.addcmul_(ap, alpha, value=-1)
        z = precondition(r) if precondition else r
        rz_new = torch.dot(r.flatten(), z.flatten())
        p.mul_(rz_new / rz).add_(z)
        rz = rz_new
        it += 1
    # the recursive residual drifts in float32: report the true one
    true = b - operator(x)
    return LaplaceResult(x + boundary, it, float(torch.linalg.vector_norm(true)) / bnorm)


def cg(fixed, values, spacing, init, tol, max_iter) -> LaplaceResult:
    """Plain conjugate gradients (see :func:`_pcg`)."""
    return _pcg(fixed, values, spacing, init, tol, max_iter, None)


def multigrid(fixed, values, spacing, init, tol, max_iter) -> LaplaceResult:
    """Conjugate gradients preconditioned by a :class:`Multigrid` V-cycle (see :func:`_pcg`)."""
    return _pcg(fixed, values, spacing, init, tol, max_iter,
                lambda free: Multigrid(free, spacing))


def jacobi(fixed: torch.Tensor, values: torch.Tensor, spacing, init: torch.Tensor, tol: float,
           max_iter: int) -> LaplaceResult:
    """Plain Jacobi sweeps with the conv3d stencil (the baseline; slow by design)."""
    free = ~fixed
    diag = 2 * sum(weights(spacing))
    h = torch.where(fixed, values, init)
    b = torch.zeros_like(h)
    b[1:-1, 1:-1, 1:-1] = neighbour_sum(values * fixed, spacing)
    bnorm = float(torch.linalg.vector_norm(b * free)) or 1.0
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
            res = float(torch.linalg.vector_norm(lap * free)) / bnorm
            if res < tol:
                break
    return LaplaceResult(h, it, res)


SOLVERS = {"multigrid": multigrid, "cg": cg, "jacobi": jacobi}


def solve_laplace(fixed, values, spacing, init, tol=1e-4, max_iter=20000, method="multigrid"):
    """Solve Delta h = 0 on the free voxels with h = values on ``fixed`` (see :data:`SOLVERS`)."""
    return SOLVERS[method](fixed, values, spacing, init, tol, max_iter)
