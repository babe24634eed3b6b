"""Vectorised geometry on triangle and quad meshes (world mm)."""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import cKDTree


def rotation(axis, degrees: float) -> np.ndarray:
    """(3, 3) rotation by ``degrees`` about ``axis`` (3,) (any length; Rodrigues' formula)."""
    u = np.asarray(axis, dtype=np.float64)
    u = u / np.linalg.norm(u)
    k = np.array([[0, -u[2], u[1]], [u[2], 0, -u[0]], [-u[1], u[0], 0]])
    a = np.radians(degrees)
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


# an organ whose volume is that of a ball of fewer than this many of its largest voxel sides
# in radius is small for its voxels (`track` warns, the report says so). Under the
# benchmark's breathing, large motion and drift (docs/accuracy.md), of the frog organs under
# 5 on thick slices (the spleen and the eye on 3 mm, the brain on 4 and 5 mm, the heart,
# kidney, lung and ileum on 5 mm) four missed a tracking goal and two came within 0.01 mm of
# one; all of 6.3 or more on 2.5-5 mm slices (the brain and the large intestine on 3 mm, the
# kidney and the ileum on 2.5 mm, the liver on 5 mm) met them
SMALL_ORGAN_VOXELS = 5.0


def voxels_across(volume_mm3: float, spacing: np.ndarray) -> float:
    """The radius of a ball of ``volume_mm3`` in units of the largest voxel side of a grid of
    ``spacing`` (3,) mm: on thick slices, about how many slices the organ's radius spans."""
    return float((3 * volume_mm3 / (4 * np.pi)) ** (1 / 3) / np.max(spacing))


def count_distinct(keys: np.ndarray) -> int:
    """Number of distinct values of a 1-D integer array: a sort and a count of its steps
    (numpy's hash-based ``unique`` takes ~80x longer on the ~10^6 edge keys of an organ's
    marching-cubes surface)."""
    if len(keys) == 0:
        return 0
    ordered = np.sort(keys)
    return int(np.count_nonzero(ordered[1:] != ordered[:-1])) + 1


def euler_characteristic(verts: np.ndarray, tris: np.ndarray) -> int:
    """V - E + F of a triangle surface (2 for a sphere, 0 for a torus, 2 - 2g for genus g)."""
    edges = np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1)
    n_edges = count_distinct(edges[:, 0].astype(np.int64) * len(verts) + edges[:, 1])
    return int(len(verts) - n_edges + len(tris))


class TriangleSurface:
    """A triangle surface with a centroid KD-tree for fast closest-point queries."""

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray, k: int = 12):
        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.triangles = np.asarray(triangles, dtype=np.int64)
        v, t = self.vertices, self.triangles
        # an unbalanced tree builds in half the time of a balanced one on a contour's 10^5
        # centroids, and the queries (a mesh's vertices) are few
        self.tree = cKDTree((v[t[:, 0]] + v[t[:, 1]] + v[t[:, 2]]) / 3, balanced_tree=False,
                            compact_nodes=False)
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
        # trimesh's vectorised closest point of paired triangles
        cp = trimesh.triangles.closest_point(self.vertices[self.triangles[idx.ravel()]], rep)
        dist = np.linalg.norm(rep - cp, axis=1).reshape(idx.shape)
        best = dist.argmin(axis=1)
        rows = np.arange(len(points))
        return cp.reshape(*idx.shape, 3)[rows, best], dist[rows, best]

    def distance(self, points: np.ndarray) -> np.ndarray:
        return self.closest(points)[1]


def quads_to_triangles(faces: np.ndarray) -> np.ndarray:
    """(F, 4) quads -> (2F, 3) triangles, split along the 0-2 diagonal, orientation kept."""
    faces = np.asarray(faces)
    return np.concatenate([faces[:, [0, 1, 2]], faces[:, [0, 2, 3]]])


def surface_area(vertices: np.ndarray, triangles: np.ndarray) -> float:
    """Area (mm^2) of a triangle surface: vertices (V, 3) mm, triangles (F, 3)."""
    v = vertices[triangles]
    return float(0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]),
                                      axis=1).sum())


def signed_volume(vertices: np.ndarray, triangles: np.ndarray) -> float:
    """Signed enclosed volume (mm^3) of a closed triangle surface: > 0 when outward."""
    v = vertices[triangles]
    return float(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0)
