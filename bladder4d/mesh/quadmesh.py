"""A small quad-mesh value with derived topology and geometry computed once."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from bladder4d.geometry import quads_to_triangles, signed_volume


@dataclass(frozen=True, eq=False)
class QuadMesh:
    """vertices (N, 3) float64 world mm; faces (F, 4) int64, counter-clockwise seen from outside."""

    vertices: np.ndarray
    faces: np.ndarray

    @cached_property
    def directed_edges(self) -> np.ndarray:
        """(4F, 2) half-edges in face order."""
        f = self.faces
        return np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 3]], f[:, [3, 0]]])

    @cached_property
    def edges(self) -> np.ndarray:
        """(E, 2) undirected unique edges, sorted (i < j)."""
        return np.unique(np.sort(self.directed_edges, axis=1), axis=0)

    @cached_property
    def edge_face_counts(self) -> np.ndarray:
        """(E,) how many faces share each undirected edge (2 everywhere on a closed manifold)."""
        _, counts = np.unique(np.sort(self.directed_edges, axis=1), axis=0, return_counts=True)
        return counts

    @cached_property
    def valence(self) -> np.ndarray:
        """(N,) number of edges at each vertex."""
        return np.bincount(self.edges.ravel(), minlength=len(self.vertices))

    @cached_property
    def euler_characteristic(self) -> int:
        return len(self.vertices) - len(self.edges) + len(self.faces)

    @cached_property
    def is_closed_manifold(self) -> bool:
        """Every edge in exactly two faces, every half-edge once (consistent orientation),
        every vertex used, and the faces around every vertex one single fan (two surfaces
        touching at a vertex are not a manifold).

        The fans are counted as connected components of the face corners: the corner of a
        face at vertex a is joined to the corner at a of the face across each edge from a;
        a manifold has exactly one component per vertex.
        """
        n_faces, n_vertices = len(self.faces), len(self.vertices)
        if n_faces == 0 or (self.edge_face_counts != 2).any():
            return False
        half = self.directed_edges  # row k * F + f: the edge from corner k of face f
        keys = half[:, 0] * n_vertices + half[:, 1]
        if len(np.unique(keys)) != len(keys):
            return False
        if (np.bincount(self.faces.ravel(), minlength=n_vertices) == 0).any():
            return False
        order = np.argsort(keys)
        twin = order[np.searchsorted(keys[order], half[:, 1] * n_vertices + half[:, 0])]
        # the twin (b -> a) leaves corner j of face g; its corner at a is corner j + 1
        corner_k, face = np.divmod(twin, n_faces)
        across = ((corner_k + 1) % 4) * n_faces + face
        graph = coo_matrix((np.ones(len(half)), (np.arange(len(half)), across)),
                           shape=(len(half), len(half)))
        fans = connected_components(graph, directed=False, return_labels=False)
        return bool(fans == n_vertices)

    @cached_property
    def neighbours(self) -> list[np.ndarray]:
        """One-ring vertex neighbours per vertex (edge-connected)."""
        e = self.edges
        both = np.concatenate([e, e[:, ::-1]])
        order = np.argsort(both[:, 0], kind="stable")
        both = both[order]
        splits = np.cumsum(np.bincount(both[:, 0], minlength=len(self.vertices)))[:-1]
        return np.split(both[:, 1], splits)

    def ring(self, vertex: int, n: int = 1) -> np.ndarray:
        """Vertices within ``n`` quad faces of ``vertex`` (the paper's 8-neighbourhood for n=1)."""
        current = {int(vertex)}
        for _ in range(n):
            touching = np.isin(self.faces, list(current)).any(axis=1)
            current |= set(np.unique(self.faces[touching]).tolist())
        return np.array(sorted(current))

    @cached_property
    def triangles(self) -> np.ndarray:
        return quads_to_triangles(self.faces)

    @cached_property
    def signed_volume(self) -> float:
        return signed_volume(self.vertices, self.triangles)

    @cached_property
    def vertex_normals(self) -> np.ndarray:
        """(N, 3) unit area-weighted normals (outward for an outward mesh)."""
        return vertex_normals(self.vertices, self.faces)

    def with_vertices(self, vertices: np.ndarray) -> QuadMesh:
        return QuadMesh(np.asarray(vertices, dtype=np.float64), self.faces)


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3) quad normals with length = quad area (mm^2): half the diagonals' cross product."""
    v = vertices[faces]
    return 0.5 * np.cross(v[:, 2] - v[:, 0], v[:, 3] - v[:, 1])


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    n = face_normals(vertices, faces)
    acc = np.zeros_like(vertices, dtype=np.float64)
    for k in range(4):
        np.add.at(acc, faces[:, k], n)
    return acc / np.maximum(np.linalg.norm(acc, axis=1, keepdims=True), 1e-12)


def vertex_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N,) a quarter of the area of each incident quad, mm^2."""
    area = np.linalg.norm(face_normals(vertices, faces), axis=1) / 4
    return np.bincount(faces.ravel(), weights=np.repeat(area, 4), minlength=len(vertices))


def inverted_faces(reference: QuadMesh, vertices: np.ndarray) -> np.ndarray:
    """Indices of quads whose corner normals flipped (negative dot with the reference) at
    ``vertices`` (N, 3): each corner's triangle is tested, so a fold inside a quad is seen.
    A corner that is flat (180 degrees) in the reference has no direction to flip from."""
    def corner_normals(v):
        f = reference.faces
        out = []
        for k in range(4):
            prev, here, nxt = v[f[:, k - 1]], v[f[:, k]], v[f[:, (k + 1) % 4]]
            out.append(np.cross(nxt - here, prev - here))
        return np.stack(out, 1)

    dots = (corner_normals(reference.vertices) * corner_normals(np.asarray(vertices))).sum(-1)
    return np.nonzero((dots < 0).any(axis=1))[0]
