"""The mesh stage: a mask frame or a mesh file -> mesh.h5."""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from bladder4d.errors import BadInput
from bladder4d.geometry import TriangleSurface
from bladder4d.io import open_sequence, read_stage, write_stage
from bladder4d.mesh import QuadMesh, load_mesh_file, quad_remesh
from bladder4d.mesh.remesh import quality
from bladder4d.mesh.surface import solid_surface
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


def surface_of(source: Path, config: dict, frame: int = 0, label: int | None = None,
               topology: str | None = None):
    """The organ's triangle surface in world mm, from a mask frame or a mesh file, plus
    the raw (unsmoothed) marching-cubes surface the mesh quality is measured against, the
    sequence (None for a mesh file) and the topology repair's record (``topology``
    overrides mesh.topology)."""
    if source.suffix.lower() in MESH_SUFFIXES:
        verts, tris = load_mesh_file(source)
        return verts, tris, (verts, tris), None, {}
    seq = open_sequence(source, label=label, threshold=config["input"]["threshold"])
    solid, (verts, tris), repair = organ_of_frame(seq, config, frame, source, topology)
    raw = (solid_surface(solid, seq.affine) if config["mesh"]["smoothing"] > 0
           else (verts, tris))
    return verts, tris, raw, seq, repair


def mesh_from(source: Path, config: dict, frame: int = 0, label: int | None = None):
    """Build the quad mesh of ``source``: returns (QuadMesh, quality record, sequence or None)."""
    m = config["mesh"]
    if m["edge_length"] <= 0 and m["vertices"] < m["min_vertices"]:
        raise BadInput(f"--vertices {m['vertices']}: below the minimum of {m['min_vertices']}")
    verts, tris, raw, seq, repair = surface_of(source, config, frame, label)

    def remesh(other_goals=True):
        return quad_remesh(verts, tris, vertices=m["vertices"], edge_length=m["edge_length"],
                           relax_iterations=m["relax_iterations"], name=str(source),
                           other_goals=other_goals)

    # handles kept by `auto` that no quad mesh carries: genus 0 before other vertex goals
    handles = m["topology"] == "auto" and repair.get("euler_after", 2) < 2
    try:
        mesh, record = remesh(other_goals=not handles)
    except BadInput:
        if not handles:
            raise
        # handles larger than half an edge that the mesh still cannot carry: genus 0
        log.warning("%s: no quad mesh carries this surface's %d handle(s); making it a "
                    "sphere topologically", source, (2 - repair["euler_after"]) // 2)
        verts, tris, raw, seq, repair = surface_of(source, config, frame, label, "sphere")
        mesh, record = remesh()
    if raw[0] is not verts:  # smoothed: measure against the raw marching-cubes surface
        started = record["seconds"]
        record.update({k: v for k, v in quality(mesh, TriangleSurface(*raw)).items()
                       if k.startswith("surface_distance")})
        record["seconds"] = started
    if seq is not None:
        record["voxel_size_mm"] = [float(s) for s in seq.spacing]
        record["topology_repair"] = repair
    return mesh, record, seq


def write_mesh(path: Path, mesh: QuadMesh, record: dict, config: dict, sources, seq=None):
    extra = {"affine": seq.affine, "grid_shape": np.array(seq.shape)} if seq is not None else {}
    write_stage(path, "mesh", {"vertices": mesh.vertices, "faces": mesh.faces, **extra},
                config=config, sources=sources, attrs={"quality": record})


def read_mesh(path: Path) -> QuadMesh:
    stage = read_stage(path, ("mesh", "track"))
    if stage.stage == "track":
        return QuadMesh(stage["trajectories"][0], stage["faces"])
    return QuadMesh(stage["vertices"], stage["faces"])


def mesh_stage(source: Path, output: Path, config: dict, frame: int, label: int | None,
               export: Path | None) -> dict:
    from bladder4d.io.export import EXPORT_FORMATS

    started = time.perf_counter()
    if export is not None and Path(export).suffix.lower() not in EXPORT_FORMATS:
        raise BadInput(f"{export}: unknown export format (use {', '.join(EXPORT_FORMATS)})")
    check_outputs([output, export], [source])
    mesh, record, seq = mesh_from(source, config, frame, label)
    write_mesh(output, mesh, record, config, [source], seq)
    if export is not None:
        from bladder4d.io.export import export_mesh

        export_mesh(export, mesh)
    log.info("mesh: %d vertices, %d quads -> %s", record["vertices"], record["quads"], output)
    return {"output": str(output), **record, "seconds": time.perf_counter() - started}
