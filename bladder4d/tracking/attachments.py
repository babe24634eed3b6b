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
    """A frame's contour as a triangle surface: vertices (P, 3) mm, triangles (K, 3), and the
    triangles' centres (K, 3) and area vectors (K, 3) (mm^2)."""

    points: torch.Tensor
    tris: torch.Tensor
    centres: torch.Tensor
    normals: torch.Tensor
    width: float
    self_points: float = 0.0
    self_varifold: float = 0.0

    @classmethod
    def from_surface(cls, verts: np.ndarray, tris: np.ndarray, width: float,
                     dtype=torch.float32, device="cpu") -> Target:
        as_t = lambda a, dt=dtype: torch.as_tensor(np.ascontiguousarray(a), dtype=dt,  # noqa: E731
                                                   device=device)
        points, faces = as_t(verts), as_t(tris, torch.int64)
        centres, normals = triangle_elements(points, faces)
        target = cls(points, faces, centres, normals, width)
        with torch.no_grad():
            target.self_points = float(gaussian(points, points, width).mean())
            target.self_varifold = float(_varifold_product(centres, normals, centres, normals,
                                                           width))
        return target


def triangle_elements(points: torch.Tensor, tris: torch.Tensor):
    """Centres (K, 3) and area vectors (K, 3) of triangles."""
    corners = points[tris]
    centres = corners.mean(1)
    normals = 0.5 * torch.linalg.cross(corners[:, 1] - corners[:, 0],
                                       corners[:, 2] - corners[:, 0])
    return centres, normals


def _varifold_product(c1, n1, c2, n2, width):
    """<S1, S2> of unoriented varifolds: sum K(c_i, c_j) (n_i . n_j)^2 / (|n_i| |n_j|)."""
    dots = n1 @ n2.T
    norms = n1.norm(dim=1)[:, None] * n2.norm(dim=1)[None, :]
    return (gaussian(c1, c2, width) * dots.pow(2) / norms.clamp_min(1e-12)).sum()


def pointcloud(points: torch.Tensor, tris: torch.Tensor, target: Target) -> torch.Tensor:
    """Kernel distance between uniform point measures (Deformetrica's PointCloud)."""
    w = target.width
    ss = gaussian(points, points, w).mean()
    st = gaussian(points, target.points, w).mean()
    return w**2 * (ss - 2 * st + target.self_points) / target.self_points


def varifold(points: torch.Tensor, tris: torch.Tensor, target: Target) -> torch.Tensor:
    """Unoriented varifold distance between the source's triangles and the target's."""
    centres, normals = triangle_elements(points, tris)
    w = target.width
    ss = _varifold_product(centres, normals, centres, normals, w)
    st = _varifold_product(centres, normals, target.centres, target.normals, w)
    return w**2 * (ss - 2 * st + target.self_varifold) / target.self_varifold


def chamfer(points: torch.Tensor, tris: torch.Tensor, target: Target) -> torch.Tensor:
    """Symmetric mean squared nearest-neighbour distance between the vertex sets (mm^2)."""
    d = sq_distances(points, target.points)
    return 0.5 * (d.min(1).values.mean() + d.min(0).values.mean())


ATTACHMENTS = {"pointcloud": pointcloud, "varifold": varifold, "chamfer": chamfer}
