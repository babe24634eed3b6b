"""The mesh stage: a mask frame or a mesh file -> mesh.h5."""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np

from bladder4d.errors import BadInput
from bladder4d.io import open_sequence, read_stage, write_stage
from bladder4d.mesh import QuadMesh, load_mesh_file, quad_remesh
from bladder4d.mesh.build import mesh_mask
from bladder4d.mesh.topology import describe_repair, organ_surface
from bladder4d.pipeline.common import check_outputs

log = logging.getLogger("bladder4d")


MESH_SUFFIXES = (".ply", ".obj", ".stl", ".vtk", ".vtu", ".off")

def organ_of_frame(seq, config: dict, frame: int, source: Path, topology: str | None = None):
    """Frame ``frame`` of ``seq`` as the organ's solid, its smoothed surface and the topology
    repair's record (:func:`organ_surface` with the [mesh] parameters; ``topology`` overrides
    mesh.topology), the repair told in one warning line."""
    m = config["mesh"]
    solid, surface, repair = organ_surface(
        seq.frame(frame), seq.affine, smoothing_mm=m["smoothing"],
        topology=topology or m["topology"], vertices=m["vertices"],
        edge_length_mm=m["edge_length"], name=f"{source} frame {frame}")
    if repair["voxels_changed"]:
        log.warning("%s frame %d: %s", source, frame, describe_repair(repair))
    return solid, surface, repair


def mesh_from(source: Path, config: dict, frame: int = 0, label: int | None = None):
    """The quad mesh of ``source`` (frame ``frame`` of a mask sequence, or a surface mesh
    file) with the [mesh] parameters: returns (QuadMesh, quality record, sequence or None)."""
    m = config["mesh"]
    if m["edge_length"] <= 0 and m["vertices"] < m["min_vertices"]:
        raise BadInput(f"--vertices {m['vertices']}: below the minimum of {m['min_vertices']}")
    if source.suffix.lower() in MESH_SUFFIXES:
        verts, tris = load_mesh_file(source)
        mesh, record = quad_remesh(verts, tris, vertices=m["vertices"],
                                   edge_length=m["edge_length"],
                                   relax_iterations=m["relax_iterations"], name=str(source),
                                   candidates=m["extractions"])
        return mesh, record, None
    seq = open_sequence(source, label=label, threshold=config["input"]["threshold"])
    mesh, record = mesh_mask(seq.frame(frame), seq.affine, vertices=m["vertices"],
                             edge_length_mm=m["edge_length"], smoothing_mm=m["smoothing"],
                             topology=m["topology"], relax_iterations=m["relax_iterations"],
                             extractions=m["extractions"], name=f"{source} frame {frame}")
    return mesh, record, seq


def write_mesh(path: Path, mesh: QuadMesh, record: dict, config: dict, sources, seq=None,
               frame: int = 0):
    """The mesh file; made from a mask sequence, it also holds the sequence's grid and the
    frame the mesh was made from (``/frames``: what ``feature -m`` computes against)."""
    extra = ({"affine": seq.affine, "grid_shape": np.array(seq.shape),
              "frames": np.array([frame], dtype=np.int64)} if seq is not None else {})
    write_stage(path, "mesh", {"vertices": mesh.vertices, "faces": mesh.faces, **extra},
                config=config, sources=sources, attrs={"quality": record})


def read_mesh(path: Path, with_quality: bool = False):
    """The quad mesh of a mesh.h5 (or a track.h5's first frame); with ``with_quality``, also
    its quality record (the mesh stage's, {} when absent)."""
    stage = read_stage(path, ("mesh", "track"))
    if stage.stage == "track":
        mesh = QuadMesh(stage["trajectories"][0], stage["faces"])
        quality = stage.attrs.get("mesh_quality", "{}")
    else:
        mesh = QuadMesh(stage["vertices"], stage["faces"])
        quality = stage.attrs.get("quality", "{}")
    return (mesh, json.loads(quality)) if with_quality else mesh


def mesh_frame(path: Path) -> int:
    """The frame a mesh file's mesh lies on: the frame it was made from (a track.h5: its
    first frame); 0 for a mesh made from a surface file or by an older version."""
    stage = read_stage(path, ("mesh", "track"))
    return int(stage["frames"][0]) if "frames" in stage.data else 0


def mesh_stage(source: Path, output: Path, config: dict, frame: int, label: int | None,
               export: Path | None) -> dict:
    from bladder4d.io.export import EXPORT_FORMATS

    started = time.perf_counter()
    if export is not None and Path(export).suffix.lower() not in EXPORT_FORMATS:
        raise BadInput(f"{export}: unknown export format (use {', '.join(EXPORT_FORMATS)})")
    check_outputs([output, export], [source])
    mesh, record, seq = mesh_from(source, config, frame, label)
    write_mesh(output, mesh, record, config, [source], seq, frame)
    if export is not None:
        from bladder4d.io.export import export_mesh

        export_mesh(export, mesh)
    log.info("mesh: %d vertices, %d quads -> %s", record["vertices"], record["quads"], output)
    return {"output": str(output), **record, "seconds": time.perf_counter() - started}
