"""Data attachments between the deformed frame-0 contour and a frame's contour, all in ~mm^2.

Each attachment is a small function ``(points (P, 3), tris (K, 3), target) -> scalar`` chosen by
name from :data:`ATTACHMENTS`; ``points``/``tris`` are the deformed source surface. Kernel
distances are divided by the target's self-norm and multiplied by the kernel width squared, so
that a small uniform offset delta costs about delta^2 in all three.

Source and target are the same kind of object (marching-cubes surfaces of two frames, built with
the same resolution), so that the attachment is exactly zero when the shapes agree; matching the
coarse quad mesh itself to a fine contour would bias the vertices (chords lie inside the surface).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from bladder4d.tracking.kernels import gaussian, sq_distances


@dataclass
class Target:
    """A frame's contour as a triangle surface: vertices (P, 3) mm, triangles (K, 3), the
    triangles' centres (K, 3) and area vectors (K, 3) (mm^2), and its varifold summarised on
    cells of ``cell`` mm: centres (C, 3) and summed tensors n n^T / |n| (C, 6)."""

    points: torch.Tensor
    tris: torch.Tensor
    centres: torch.Tensor
    normals: torch.Tensor
    width: float
    cell_centres: torch.Tensor | None = None
    cell_tensors: torch.Tensor | None = None
    self_points: float = 0.0
    self_varifold: float = 0.0

    @classmethod
    def from_surface(cls, verts: np.ndarray, tris: np.ndarray, width: float,
                     dtype=torch.float32, device="cpu", cell: float = 0.0) -> Target:
        """``cell`` > 0 (mm) sums the varifold's triangles per cubic cell (at their
        area-weighted centre): exact in the tensors, an O((cell / width)^2) shift in the
        kernel, and many fewer kernel entries against a fine contour."""
        as_t = lambda a, dt=dtype: torch.as_tensor(np.ascontiguousarray(a), dtype=dt,  # noqa: E731
                                                   device=device)
        points, faces = as_t(verts), as_t(tris, torch.int64)
        centres, normals = triangle_elements(points, faces)
        tensors = normal_tensors(normals)
        if cell > 0:
            cells = torch.floor(centres / cell).to(torch.int64)
            cells -= cells.min(0).values
            extent = cells.max(0).values + 1
            # one int64 key per cell: a 1-D unique is ~10x faster than unique(dim=0)
            key = (cells[:, 0] * extent[1] + cells[:, 1]) * extent[2] + cells[:, 2]
            _, index = torch.unique(key, return_inverse=True)
            n_cells = int(index.max()) + 1
            area = normals.norm(dim=1, keepdim=True)
            summed = torch.zeros((n_cells, 4), dtype=dtype, device=device)
            summed.index_add_(0, index, torch.cat([centres * area, area], 1))
            cell_centres = summed[:, :3] / summed[:, 3:].clamp_min(1e-12)
            cell_tensors = torch.zeros((n_cells, 6), dtype=dtype, device=device)
            cell_tensors.index_add_(0, index, tensors)
        else:
            cell_centres, cell_tensors = centres, tensors
        target = cls(points, faces, centres, normals, width, cell_centres, cell_tensors)
        with torch.no_grad():
            target.self_varifold = float(_varifold_product(cell_centres, cell_tensors,
                                                           cell_centres, cell_tensors, width))
        return target


def triangle_elements(points: torch.Tensor, tris: torch.Tensor):
    """Centres (K, 3) and area vectors (K, 3) of triangles."""
    corners = points[tris]
    centres = corners.mean(1)
    normals = 0.5 * torch.linalg.cross(corners[:, 1] - corners[:, 0],
                                       corners[:, 2] - corners[:, 0])
    return centres, normals


def normal_tensors(normals: torch.Tensor) -> torch.Tensor:
    """(K, 6) components (xx, yy, zz, xy, xz, yz) of n n^T / |n| for area vectors n (K, 3)."""
    x, y, z = normals.unbind(1)
    norm = normals.norm(dim=1).clamp_min(1e-12)
    return torch.stack([x * x, y * y, z * z, x * y, x * z, y * z], 1) / norm[:, None]


def _varifold_product(c1, t1, c2, t2, width):
    """<S1, S2> of unoriented varifolds, sum K(c_i, c_j) (n_i . n_j)^2 / (|n_i| |n_j|),
    written as the Frobenius product of the tensors n n^T / |n| (one matmul)."""
    return VarifoldProduct.apply(c1, t1, c2, t2, width)


class VarifoldProduct(torch.autograd.Function):
    """sum_ij K_ij F_ij with K = exp(-|c1_i - c2_j|^2 / w^2) and F = (t1 * [1,1,1,2,2,2]) t2^T,
    for centres c (n, 3) and tensors t (n, 6), with the gradient written out (M = K * F):

      d/dc1 = -(2 / w^2) (diag(M 1) c1 - M c2),   d/dt1 = (K t2) * [1,1,1,2,2,2],

    and the transposed forms for c2, t2. The attachment is the other hot loop of a
    registration: one kernel matrix and two matmuls each way instead of autograd's ~20 passes
    over the (n1, n2) matrices (tests check it against autograd of the plain expression).
    """

    @staticmethod
    def forward(ctx, c1, t1, c2, t2, width):
        double = torch.tensor([1.0, 1.0, 1.0, 2.0, 2.0, 2.0], dtype=t1.dtype, device=t1.device)
        k = gaussian(c1, c2, width)
        m = torch.mul(k, (t1 * double) @ t2.T)
        ctx.save_for_backward(c1, t1, c2, t2, k, m, double)
        ctx.width = width
        ctx.same = c1 is c2 and t1 is t2   # the self term: M is symmetric
        return m.sum()

    @staticmethod
    def backward(ctx, grad):
        c1, t1, c2, t2, k, m, double = ctx.saved_tensors
        s = -2.0 / ctx.width**2 * grad
        need = ctx.needs_input_grad
        grads = [None] * 5
        if ctx.same or need[0]:
            grads[0] = s * (m.sum(1, keepdim=True) * c1 - m @ c2)
        if ctx.same or need[1]:
            grads[1] = grad * (k @ t2) * double
        if ctx.same:  # one tensor on both sides: M is symmetric, both sides give the same
            return 2 * grads[0], 2 * grads[1], None, None, None
        if need[2]:
            grads[2] = s * (m.sum(0)[:, None] * c2 - m.T @ c1)
        if need[3]:
            grads[3] = grad * (k.T @ (t1 * double))
        return tuple(grads)


def pointcloud(points: torch.Tensor, tris: torch.Tensor, target: Target) -> torch.Tensor:
    """Kernel distance between uniform point measures (Deformetrica's PointCloud)."""
    w = target.width
    if not target.self_points:  # computed on first use (a fine contour makes it costly)
        with torch.no_grad():
            target.self_points = float(gaussian(target.points, target.points, w).mean())
    ss = gaussian(points, points, w).mean()
    st = gaussian(points, target.points, w).mean()
    return w**2 * (ss - 2 * st + target.self_points) / target.self_points


def varifold(points: torch.Tensor, tris: torch.Tensor, target: Target) -> torch.Tensor:
    """Unoriented varifold distance between the source's triangles and the target's."""
    centres, normals = triangle_elements(points, tris)
    tensors = normal_tensors(normals)
    w = target.width
    ss = _varifold_product(centres, tensors, centres, tensors, w)
    st = _varifold_product(centres, tensors, target.cell_centres, target.cell_tensors, w)
    return w**2 * (ss - 2 * st + target.self_varifold) / target.self_varifold


def chamfer(points: torch.Tensor, tris: torch.Tensor, target: Target) -> torch.Tensor:
    """Symmetric mean squared nearest-neighbour distance between the vertex sets (mm^2)."""
    d = sq_distances(points, target.points)
    return 0.5 * (d.min(1).values.mean() + d.min(0).values.mean())


ATTACHMENTS = {"pointcloud": pointcloud, "varifold": varifold, "chamfer": chamfer}
