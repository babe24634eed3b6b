"""A 4D mesh series for ParaView: one VTU per frame and a .pvd collection.

meshio writes the VTU files; it has no writer of ParaView's .pvd collection (a short XML
list of the frames and their times), so that list is written here."""

from __future__ import annotations

from pathlib import Path

import meshio
import numpy as np

from bladder4d.io import atomic_path


def write_series(folder: Path, vertices, faces, maps: dict[str, np.ndarray], time_s) -> Path:
    """One VTU per frame (quads, every feature and the displacement from frame 0 as point
    data) and a ParaView ``.pvd`` collection listing them with their times."""
    folder.mkdir(parents=True, exist_ok=True)
    entries = []
    for t in range(len(vertices)):
        point_data = {k.replace("/", "_"): np.ascontiguousarray(v[t]) for k, v in maps.items()}
        point_data["displacement"] = vertices[t] - vertices[0]
        name = f"frame_{t:04d}.vtu"
        with atomic_path(folder / name) as tmp:
            meshio.write(tmp, meshio.Mesh(vertices[t], [("quad", faces)], point_data=point_data),
                         file_format="vtu")
        entries.append(f'    <DataSet timestep="{time_s[t]:.6g}" part="0" file="{name}"/>')
    pvd = ('<?xml version="1.0"?>\n<VTKFile type="Collection" version="0.1">\n  <Collection>\n'
           + "\n".join(entries) + "\n  </Collection>\n</VTKFile>\n")
    with atomic_path(folder / "series.pvd") as tmp:
        tmp.write_text(pvd)
    return folder / "series.pvd"
