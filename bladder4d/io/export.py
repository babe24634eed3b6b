"""Mesh exports that ParaView and 3D Slicer open with the quads intact (meshio)."""

from __future__ import annotations

from pathlib import Path

import meshio
import numpy as np

from bladder4d.errors import BadInput
from bladder4d.io.atomic import atomic_path

EXPORT_FORMATS = {".vtk": "vtk", ".vtu": "vtu", ".obj": "obj", ".ply": "ply"}


def export_mesh(path: str | Path, mesh, point_data: dict[str, np.ndarray] | None = None) -> Path:
    """Write a quad mesh (``.vtk``, ``.vtu``, ``.obj`` or ``.ply``) atomically, with point data."""
    path = Path(path)
    fmt = EXPORT_FORMATS.get(path.suffix.lower())
    if fmt is None:
        raise BadInput(f"{path}: unknown export format (use {', '.join(EXPORT_FORMATS)})")
    data = {k: np.asarray(v, dtype=np.float64) for k, v in (point_data or {}).items()}
    m = meshio.Mesh(np.asarray(mesh.vertices, dtype=np.float64),
                    [("quad", np.asarray(mesh.faces, dtype=np.int64))],
                    point_data=data if fmt in ("vtk", "vtu") else {})
    with atomic_path(path) as tmp:
        kwargs = {"binary": True} if fmt in ("vtk", "ply") else {}
        meshio.write(tmp, m, file_format=fmt, **kwargs)
    return path
