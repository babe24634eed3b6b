"""A closed, outward triangle surface from a user's mesh file (PLY, OBJ, STL, VTK, OFF):
the largest part kept, holes filled, large holes closed by voxelising."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from scipy import ndimage

from bladder4d.errors import BadInput
from bladder4d.io.nifti import subgrid_affine
from bladder4d.mesh.surface import mask_surface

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
        mesh = _close_by_voxelising(mesh, path)
    mesh.fix_normals()
    if mesh.volume < 0:
        mesh.invert()
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)


def _close_by_voxelising(mesh, path: Path):
    """Close large holes: voxelise the open surface, close morphologically, fill, re-contour."""
    import trimesh

    extent = float(mesh.extents.max())
    pitch = extent / 120.0
    voxels = mesh.voxelized(pitch)
    pad = 16
    shell = np.pad(voxels.matrix, pad)
    for iterations in (2, 4, 8, 12):  # the smallest closing that seals the holes
        closed = ndimage.binary_closing(shell, iterations=iterations)
        filled = ndimage.binary_fill_holes(closed)
        if filled.sum() > 1.2 * closed.sum():
            break
    else:
        raise BadInput(f"{path}: the mesh is open and its holes cannot be closed")
    affine = subgrid_affine(voxels.transform, np.full(3, -pad))  # the padded grid's affine
    verts, faces = mask_surface(filled, affine, smoothing_mm=pitch, name=str(path))
    return trimesh.Trimesh(verts, faces, process=True)
