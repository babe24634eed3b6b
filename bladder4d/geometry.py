"""Vectorised geometry on triangle and quad meshes (world mm)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def closest_points_on_triangles(
    points: np.ndarray, tri_vertices: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Closest point of each triangle to each point (Ericson, Real-Time Collision Detection 5.1.5).

    points (N, 3) paired with tri_vertices (N, 3, 3); returns closest points (N, 3), distances (N,).
    """
    p = points
    a, b, c = tri_vertices[:, 0], tri_vertices[:, 1], tri_vertices[:, 2]
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    bp = p - b
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    cp = p - c
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    denom = va + vb + vc
    denom = np.where(np.abs(denom) < 1e-30, 1e-30, denom)
    v = vb / denom
    w = vc / denom
    result = a + ab * v[:, None] + ac * w[:, None]  # interior by default

    def put(cond, value):
        result[cond] = value[cond]

    with np.errstate(divide="ignore", invalid="ignore"):
        # edge regions (checked before vertices so that vertices win where both apply)
        cond_bc = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
        wbc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        put(cond_bc, b + (c - b) * np.nan_to_num(wbc)[:, None])
        cond_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        wac = d2 / (d2 - d6)
        put(cond_ac, a + ac * np.nan_to_num(wac)[:, None])
        cond_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        vab = d1 / (d1 - d3)
        put(cond_ab, a + ab * np.nan_to_num(vab)[:, None])
    put((d6 >= 0) & (d5 <= d6), c)
    put((d3 >= 0) & (d4 <= d3), b)
    put((d1 <= 0) & (d2 <= 0), a)
    return result, np.linalg.norm(p - result, axis=-1)


class TriangleSurface:
    """A triangle surface with a centroid KD-tree for fast closest-point queries."""

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray, k: int = 12):
        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.triangles = np.asarray(triangles, dtype=np.int64)
        self.corners = self.vertices[self.triangles]  # (F, 3, 3)
        self.tree = cKDTree(self.corners.mean(axis=1))
        self.k = min(k, len(self.triangles))

    def closest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Closest surface points (N, 3) and distances (N,) in mm for query points (N, 3).

        Exact among the ``k`` triangles with the nearest centroids, which is exact for the
        near-surface queries we make (triangles much smaller than the distance scale).
        """
        points = np.asarray(points, dtype=np.float64)
        _, idx = self.tree.query(points, k=self.k)
        idx = idx.reshape(len(points), -1)
        rep = np.repeat(points, idx.shape[1], axis=0)
        cp, dist = closest_points_on_triangles(rep, self.corners[idx.ravel()])
        dist = dist.reshape(idx.shape)
        best = dist.argmin(axis=1)
        rows = np.arange(len(points))
        return cp.reshape(*idx.shape, 3)[rows, best], dist[rows, best]

    def distance(self, points: np.ndarray) -> np.ndarray:
        return self.closest(points)[1]


def quads_to_triangles(faces: np.ndarray) -> np.ndarray:
    """(F, 4) quads -> (2F, 3) triangles, split along the 0-2 diagonal, orientation kept."""
    faces = np.asarray(faces)
    return np.concatenate([faces[:, [0, 1, 2]], faces[:, [0, 2, 3]]])


def signed_volume(vertices: np.ndarray, triangles: np.ndarray) -> float:
    """Signed enclosed volume (mm^3) of a closed triangle surface: > 0 when outward."""
    v = vertices[triangles]
    return float(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0)
