"""Green-Lagrange strain of the tracked quad mesh relative to frame 0 (edge-based, per vertex).

Per edge, with its rest length r (frame 0) and its length now n (frame t):
E = (n^2 - r^2) / (2 r^2); per vertex: the mean over its incident edges. Also the vertex
area ratio A_t / A_0 and the elongation, the mean incident edge stretch n / r (1 = unchanged).
"""

from __future__ import annotations

import numpy as np

from bladder4d.mesh.quadmesh import QuadMesh, vertex_areas


def strain(reference: QuadMesh, vertices: np.ndarray) -> dict[str, np.ndarray]:
    """Per-vertex strain, area ratio and elongation, each (N,), of ``vertices`` (N, 3) mm."""
    e = reference.edges
    rest = np.linalg.norm(reference.vertices[e[:, 1]] - reference.vertices[e[:, 0]], axis=1)
    now = np.linalg.norm(vertices[e[:, 1]] - vertices[e[:, 0]], axis=1)
    n = len(vertices)
    degree = np.bincount(e.ravel(), minlength=n)

    def per_vertex(values):
        return np.bincount(e.ravel(), weights=np.repeat(values, 2), minlength=n) / degree

    return {
        "strain": per_vertex((now**2 - rest**2) / (2 * rest**2)),
        "area_ratio": vertex_areas(vertices, reference.faces)
        / vertex_areas(reference.vertices, reference.faces),
        "elongation": per_vertex(now / rest),
    }
