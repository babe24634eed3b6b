"""Data attachments between the deformed reference contour and a frame's contour, in ~mm^2.

Each attachment is a small function ``(centres (C, 3), tensors (C, 6), target, width) ->
scalar`` chosen by name from :data:`ATTACHMENTS`: the reference contour's cell elements
carried by the flow (:func:`transported`), ``width`` (mm) the attachment kernel's. Kernel
distances are divided by the target's self-norm and multiplied by the width squared, so that
a small uniform offset delta costs about delta^2 in all three.

Source and target are the same kind of object (the smoothed marching-cubes surfaces of two
frames, summed over the same absolute cells), so that the attachment is exactly zero, and the
identity the optimum, when the two masks agree. The tracked mesh vertices are carried by the
flow as passive points: matching the coarse quad mesh itself to a fine contour would bias and
slide them (its chords lie inside the surface).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from bladder4d.tracking.kernels import gaussian, gaussian_product, sq_distances, thin_matmul

_CELL_OFFSET = 1 << 20  # cell indices are shifted by this to key them as non-negative int64


def cell_keys(centres: torch.Tensor, cell: float) -> torch.Tensor:
    """(K,) int64 key of the cubic cell of side ``cell`` mm that holds each centre (K, 3).

    The grid is absolute (anchored at the coordinates' origin), so that two surfaces in the
    same coordinates are summed over the same cells: the source and target summaries of two
    equal masks are then equal, and the attachment between them is exactly zero.
    """
    cells = torch.floor(centres / cell).to(torch.int64) + _CELL_OFFSET
    return (cells[:, 0] << 42) | (cells[:, 1] << 21) | cells[:, 2]


def summed_per_cell(centres: torch.Tensor, tensors: torch.Tensor, normals: torch.Tensor,
                    cell: float):
    """The varifold of a triangle surface, its triangles' elements (centres (K, 3) mm,
    tensors (K, 6) n n^T / |n|, area vectors n (K, 3) mm^2), summed per cubic cell of ``cell``
    mm (0: every triangle its own element): area-weighted centres (C, 3) mm, tensors (C, 6)
    and area vectors (C, 3) mm^2."""
    if cell <= 0:
        return centres, tensors, normals
    _, index = torch.unique(cell_keys(centres, cell), return_inverse=True)
    n_cells = int(index.max()) + 1
    area = normals.norm(dim=1, keepdim=True)
    sums = centres.new_zeros((n_cells, 13)).index_add_(
        0, index, torch.cat([centres * area, area, tensors, normals], 1))
    return sums[:, :3] / sums[:, 3:4].clamp_min(1e-12), sums[:, 4:10], sums[:, 10:]


_SYM = ((0, 3, 4), (3, 1, 5), (4, 5, 2))  # (xx, yy, zz, xy, xz, yz) -> 3 x 3


def transported(tensors: torch.Tensor, normals: torch.Tensor, jacobians: torch.Tensor):
    """Varifold elements (C, 6) with oriented area vectors (C, 3) carried by a map whose
    Jacobians at them are (C, 3, 3) (or one (3, 3) for an affine map).

    Area vectors map as n -> det(J) J^-T n; a cell's tensor sum n n^T / |n| (nearly flat within
    a cell) maps as T -> |det J| M T M^T / |M u|, M = J^-T, u the cell's unit normal, which is
    exact for a flat cell and the identity when J = I. Returns the tensors (C, 6) and area
    vectors (C, 3).
    """
    m = torch.linalg.inv(jacobians).transpose(-1, -2)
    det = torch.linalg.det(jacobians)
    unit = normals / normals.norm(dim=1, keepdim=True).clamp_min(1e-12)
    full = tensors[:, [i for row in _SYM for i in row]].view(-1, 3, 3)
    moved = m @ full @ m.transpose(-1, -2)
    stretch = (m @ unit[:, :, None]).squeeze(-1).norm(dim=1)
    moved = moved * (det.abs() / stretch.clamp_min(1e-12)).reshape(-1, 1, 1)
    six = torch.stack([moved[:, 0, 0], moved[:, 1, 1], moved[:, 2, 2], moved[:, 0, 1],
                       moved[:, 0, 2], moved[:, 1, 2]], 1)
    return six, det.reshape(-1, 1) * (m @ normals[:, :, None]).squeeze(-1)


@dataclass
class Target:
    """A frame's contour (marching-cubes triangles) summed per cell of the absolute grid
    (:func:`summed_per_cell`): ``cell_centres`` (C, 3) mm, ``cell_tensors`` (C, 6),
    ``cell_normals`` (C, 3). The reference frame's summary is the source that registrations
    carry; its self-products are cached per kernel width.
    """

    cell_centres: torch.Tensor
    cell_tensors: torch.Tensor
    cell_normals: torch.Tensor
    _self: dict = field(default_factory=dict, repr=False)

    @classmethod
    def from_surface(cls, verts: np.ndarray, tris: np.ndarray, dtype=torch.float32,
                     device="cpu", cell: float = 0.0) -> Target:
        """``cell`` > 0 (mm) sums the varifold's triangles per cubic cell (at their
        area-weighted centre): exact in the tensors, an O((cell / width)^2) shift in the
        kernel, and many fewer kernel entries against a fine contour."""
        return cls.levels_from_surface(verts, tris, dtype, device, [cell])[0]

    @classmethod
    def levels_from_surface(cls, verts: np.ndarray, tris: np.ndarray, dtype=torch.float32,
                            device="cpu", cells: Sequence[float] = (0.0,),
                            voxel_axes_mm: np.ndarray | None = None,
                            max_ratio: float = math.inf) -> list[Target]:
        """One summary per cell size of ``cells`` (mm) of one surface (:meth:`from_surface`),
        its triangles' elements computed once. ``voxel_axes_mm`` (3, 3), the voxel axes (as
        columns, mm) of the image the surface was drawn from: each triangle's tensor is
        weighted by how precisely that grid places it, its sides counted up to ``max_ratio``
        times the smallest (:func:`grid_weights`)."""
        points = torch.as_tensor(np.ascontiguousarray(verts), dtype=dtype, device=device)
        faces = torch.as_tensor(np.ascontiguousarray(tris), dtype=torch.int64, device=device)
        centres, normals = triangle_elements(points, faces)
        tensors = normal_tensors(normals)
        if voxel_axes_mm is not None:
            tensors = tensors * grid_weights(normals, voxel_axes_mm, max_ratio)[:, None]
        return [cls(*summed_per_cell(centres, tensors, normals, cell)) for cell in cells]

    def self_product(self, kind: str, width: float) -> float:
        """<T, T> of the ``kind`` ("varifold" or "points") measure at kernel ``width`` mm."""
        key = (kind, width)
        if key not in self._self:
            with torch.no_grad():
                c, t = self.cell_centres, self.cell_tensors
                self._self[key] = float(_varifold_product(c, t, c, t, width) if kind == "varifold"
                                        else gaussian(c, c, width).mean())
        return self._self[key]


def grid_weights(normals: torch.Tensor, voxel_axes_mm: np.ndarray,
                 max_ratio: float = math.inf) -> torch.Tensor:
    """(K,) weights h_min / sigma(n) of surface elements (area vectors ``normals`` (K, 3)) by
    how precisely a voxel grid places each along its normal: a mask's boundary facing along
    voxel axis k sits to within that axis's side h_k, so that an element of unit normal n is
    placed to sigma(n)^2 = sum_k (n . a_k)^2 h_k^2 (a_k the unit axes, the columns of
    ``voxel_axes_mm`` (3, 3) divided by their lengths h_k; each h_k counted up to
    ``max_ratio`` times the smallest). On thick slices the surface facing along the slices
    (whose position is known to a slice, and changes by one as the organ moves through them)
    weighs less than the surface facing across them (known to a pixel). In a varifold
    product two elements' weights multiply, so that an element's squared distance counts
    1 / sigma^2, as in a likelihood. All ones on isotropic voxels; at most one."""
    axes = torch.as_tensor(np.asarray(voxel_axes_mm, dtype=np.float64), dtype=normals.dtype,
                           device=normals.device)
    lengths = axes.norm(dim=0)
    sides = lengths.clamp_max(float(lengths.min()) * max_ratio)
    unit = normals / normals.norm(dim=1, keepdim=True).clamp_min(1e-12)
    spread = ((unit @ (axes / lengths)) ** 2 * sides**2).sum(1)
    return (sides.min() / spread.clamp_min(1e-12).sqrt()).clamp_max(1.0)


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
    for centres c (n, 3) and tensors t (n, 6), with the gradient written out. Neither F nor
    M = K * F is formed: every sum over j is one thin product of K, with D = [1,1,1,2,2,2],

      value = sum_i (t1 D)_i . (K t2)_i,          d/dt1 = (K t2) D,
      d/dc1 = -(2 / w^2) (diag(M 1) c1 - M c2),   M 1 = rows of (t1 D) . (K t2),
      (M c2)_i = sum_a (t1 D)_ia (K (t2_a c2))_i,

    and the transposed forms for c2, t2. The attachment is the other hot loop of a
    registration. Where only the first side needs a gradient (the source against a fixed
    target, or the self term, whose K is symmetric), the forward takes K t2 and K (t2 c2^T)
    in one product of 24 columns and K is never kept (:func:`gaussian_product`, a block of
    rows at a time): one pass over it instead of three.
    Tests check it against autograd of the plain expression.
    """

    @staticmethod
    def forward(ctx, c1, t1, c2, t2, width):
        double = torch.tensor([1.0, 1.0, 1.0, 2.0, 2.0, 2.0], dtype=t1.dtype, device=t1.device)
        need = ctx.needs_input_grad
        ctx.width = width
        ctx.same = c1 is c2 and t1 is t2   # the self term: K is symmetric
        ctx.one_sided = ctx.same or not (need[2] or need[3])
        if ctx.one_sided:
            both = gaussian_product(c1, c2, torch.cat([t2, _outer(t2, c2)], 1), width)
            kt2, kt2c2 = both[:, :6], both[:, 6:]
            ctx.save_for_backward(c1, t1, kt2, kt2c2, double)
        else:
            k = gaussian(c1, c2, width)
            kt2 = thin_matmul(k, t2)
            ctx.save_for_backward(c1, t1, c2, t2, k, kt2, double)
        return (t1 * double * kt2).sum()

    @staticmethod
    def _side(c1, t1d, kt2, kt2c2, s):
        """Gradient of sum K F w.r.t. c1 (times ``s``), from K t2 = ``kt2`` and K (t2 c2^T) =
        ``kt2c2`` (n, 18); ``t1d`` = t1 D."""
        row_sums = (t1d * kt2).sum(1, keepdim=True)
        m_c2 = (t1d[:, :, None] * kt2c2.reshape(len(c1), 6, 3)).sum(1)
        return s * (row_sums * c1 - m_c2)

    @staticmethod
    def backward(ctx, grad):
        s = -2.0 / ctx.width**2 * grad
        if ctx.one_sided:
            c1, t1, kt2, kt2c2, double = ctx.saved_tensors
            factor = 2 if ctx.same else 1  # the self term: both sides give the same
            return (factor * VarifoldProduct._side(c1, t1 * double, kt2, kt2c2, s),
                    factor * grad * kt2 * double, None, None, None)
        c1, t1, c2, t2, k, kt2, double = ctx.saved_tensors
        need = ctx.needs_input_grad
        grads = [None] * 5
        if need[0]:
            grads[0] = VarifoldProduct._side(c1, t1 * double, kt2,
                                             thin_matmul(k, _outer(t2, c2)), s)
        if need[1]:
            grads[1] = grad * kt2 * double
        kt1 = thin_matmul(k.T, t1)
        if need[2]:
            grads[2] = VarifoldProduct._side(c2, t2 * double, kt1,
                                             thin_matmul(k.T, _outer(t1, c1)), s)
        if need[3]:
            grads[3] = grad * kt1 * double
        return tuple(grads)


def _outer(t: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """(n, 18): the products t_a c_b of tensors (n, 6) and centres (n, 3), a-major."""
    return (t[:, :, None] * c[:, None, :]).reshape(len(c), 18)


def pointcloud(centres: torch.Tensor, tensors: torch.Tensor, target: Target,
               width: float) -> torch.Tensor:
    """Kernel distance between uniform measures on the cell centres (Deformetrica's
    PointCloud on the summaries)."""
    tt = target.self_product("points", width)
    ss = gaussian(centres, centres, width).mean()
    st = gaussian(centres, target.cell_centres, width).mean()
    return width**2 * (ss - 2 * st + tt) / tt


def varifold(centres: torch.Tensor, tensors: torch.Tensor, target: Target,
             width: float) -> torch.Tensor:
    """Unoriented varifold distance between source elements (centres (C, 3), tensors (C, 6))
    and the target's cells."""
    tt = target.self_product("varifold", width)
    ss = _varifold_product(centres, tensors, centres, tensors, width)
    st = _varifold_product(centres, tensors, target.cell_centres, target.cell_tensors, width)
    return width**2 * (ss - 2 * st + tt) / tt


def chamfer(centres: torch.Tensor, tensors: torch.Tensor, target: Target,
            width: float) -> torch.Tensor:
    """Symmetric mean squared nearest-neighbour distance between the cell centres (mm^2);
    ``width`` is unused."""
    d = sq_distances(centres, target.cell_centres)
    return 0.5 * (d.min(1).values.mean() + d.min(0).values.mean())


ATTACHMENTS = {"pointcloud": pointcloud, "varifold": varifold, "chamfer": chamfer}
