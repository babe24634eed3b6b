"""A closed, outward triangle surface from a user's mesh file (PLY, OBJ, STL, VTK, OFF):
the largest part kept, holes capped, and the capped surface re-made closed by voxelising."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from scipy import ndimage

from bladder4d.errors import BadInput
from bladder4d.mesh.surface import holes_filled, largest_component, solid_surface

log = logging.getLogger("bladder4d")


def load_mesh_file(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """A triangle surface (V, 3), (F, 3) from PLY/OBJ/STL/VTK/OFF; holes closed, outward."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise BadInput(f"{path}: file not found")
    try:
        if path.suffix.lower() in (".vtk", ".vtu"):
            import meshio

            m = meshio.read(path)
            tris = np.concatenate([c.data for c in m.cells if c.type == "triangle"]) if any(
                c.type == "triangle" for c in m.cells) else None
            quads = [c.data for c in m.cells if c.type == "quad"]
            parts = ([tris] if tris is not None else []) + [
                np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]]) for q in quads]
            mesh = trimesh.Trimesh(m.points, np.concatenate(parts), process=True)
        else:
            mesh = trimesh.load(path, force="mesh", process=True)
    except Exception as exc:
        raise BadInput(f"{path}: not a readable surface mesh ({exc})") from None
    if len(mesh.faces) == 0:
        raise BadInput(f"{path}: mesh has no faces")
    mesh.merge_vertices()
    parts = mesh.split(only_watertight=False)
    if len(parts) > 1:
        mesh = max(parts, key=lambda m: len(m.faces))
        log.warning("%s: kept the largest of %d connected parts", path, len(parts))
    if not mesh.is_watertight:
        mesh.fill_holes()
    if not mesh.is_watertight:
        # large holes (a scan's open base): each boundary loop capped by a fan, then the
        # capped surface voxelised, closed and re-contoured (a fan over a curved loop can
        # cross the surface; the voxels make one closed surface of it)
        capped = capped_faces(np.asarray(mesh.vertices), np.asarray(mesh.faces))
        mesh = _close_by_voxelising(trimesh.Trimesh(*capped, process=False), path)
    mesh.fix_normals()
    if mesh.volume < 0:
        mesh.invert()
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)


def capped_faces(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cap every hole of an oriented triangle surface (V, 3), (F, 3) by a fan to the mean of
    its boundary loop's vertices. Returns the vertices with one centre per loop appended
    (V + L, 3) and the faces with the caps (F + B, 3), B the boundary edges, each cap
    triangle oriented as its neighbour. Loops are the connected components of the boundary
    edges (edges of one face only)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    directed = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    key = np.sort(directed, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    boundary = directed[counts[inverse.ravel()] == 1]
    if len(boundary) == 0:
        return vertices, faces
    n = len(vertices)
    graph = coo_matrix((np.ones(len(boundary)), (boundary[:, 0], boundary[:, 1])), (n, n))
    _, labels = connected_components(graph, directed=False)
    loop = np.unique(labels[boundary[:, 0]], return_inverse=True)[1]
    on = np.unique(boundary[:, 0])
    loop_of_vertex = np.unique(labels[on], return_inverse=True)[1]
    centres = np.zeros((loop.max() + 1, 3))
    np.add.at(centres, loop_of_vertex, vertices[on])
    centres /= np.bincount(loop_of_vertex)[:, None]
    caps = np.stack([boundary[:, 1], boundary[:, 0], n + loop], 1)
    return np.concatenate([vertices, centres]), np.concatenate([faces, caps])


def surface_voxels(vertices: np.ndarray, faces: np.ndarray, pitch: float,
                   pad: int) -> tuple[np.ndarray, np.ndarray]:
    """The voxels of side ``pitch`` that a triangle surface (V, 3), (F, 3) passes through, on a
    grid over its box grown by ``pad`` voxels: (X, Y, Z) bool and its (4, 4) voxel -> world
    affine. Each triangle is sampled on a barycentric lattice finer than half a voxel, so
    that the marked voxels leave no gap a fill could leak through."""
    lo = vertices.min(0) - pad * pitch
    shape = np.ceil((vertices.max(0) - lo) / pitch).astype(int) + pad + 1
    corners = vertices[faces]  # (F, 3, 3)
    longest = np.linalg.norm(corners - corners[:, [1, 2, 0]], axis=2).max(1)
    steps = np.maximum(np.ceil(2 * longest / pitch).astype(int), 1)
    grid = np.zeros(shape, bool)
    for k in np.unique(steps):  # a few lattice sizes: one vectorised pass each
        i, j = np.nonzero(np.add.outer(np.arange(k + 1), np.arange(k + 1)) <= k)
        weights = np.stack([k - i - j, i, j], 1) / k  # (W, 3)
        points = np.einsum("wc,fcd->fwd", weights, corners[steps == k]).reshape(-1, 3)
        index = np.floor((points - lo) / pitch).astype(int)
        grid[index[:, 0], index[:, 1], index[:, 2]] = True
    affine = np.diag([pitch, pitch, pitch, 1.0])
    affine[:3, 3] = lo + pitch / 2  # voxel centres
    return grid, affine


def _close_by_voxelising(mesh, path: Path):
    """Make a surface one closed surface: voxelise it (1/120 of its extent, whatever its
    unit), close morphologically, fill, re-contour (smoothed by one voxel). Raises BadInput
    when no closing up to 12 voxels encloses a volume."""
    import trimesh

    pitch = float(mesh.extents.max()) / 120.0
    shell, affine = surface_voxels(np.asarray(mesh.vertices), np.asarray(mesh.faces), pitch,
                                   pad=16)
    for iterations in (1, 2, 4, 8, 12):  # the smallest closing that seals the holes
        closed = ndimage.binary_closing(shell, iterations=iterations)
        filled = holes_filled(closed)
        if filled.sum() > 1.2 * closed.sum():
            break
    else:
        raise BadInput(f"{path}: the mesh is open and its holes cannot be closed")
    solid = largest_component(filled, str(path))
    # the surface runs through the middle of the voxels it passes through: those count half
    # (their outer faces would put it half a voxel out; measured on the bunny: a mean 0.13
    # voxel from the scan's vertices instead of 0.62)
    verts, faces = solid_surface(solid - 0.5 * (shell & solid), affine, smoothing_mm=pitch)
    # not processed: trimesh's absolute merge tolerance would fuse the close vertices of a
    # smoothed contour of a surface in metres
    return trimesh.Trimesh(verts, faces, process=False)
