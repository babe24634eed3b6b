"""Stage drivers: files in -> pure functions -> files out. The CLI and ``run`` call these."""

from __future__ import annotations

import logging
import time
from pathlib import Path

import nibabel as nib
import numpy as np

from bladder4d import phantom as phantom_mod
from bladder4d.errors import BadInput
from bladder4d.io import atomic_path, open_sequence, read_stage, write_stage
from bladder4d.mesh import QuadMesh, load_mesh_file, mask_surface, quad_remesh
from bladder4d.mesh.remesh import quality
from bladder4d.geometry import TriangleSurface

log = logging.getLogger("bladder4d")

MESH_SUFFIXES = (".ply", ".obj", ".stl", ".vtk", ".vtu", ".off")


# ----------------------------------------------------------------------------- phantom
def make_phantom(output: Path, truth: Path, config: dict) -> dict:
    """Write the phantom 4D NIfTI and its ground-truth motion file."""
    p = config["phantom"]
    if p["frames"] < 1 or min(p["shape"]) < 16:
        raise BadInput("phantom: need at least 1 frame and a grid of at least 16 voxels a side")
    frames, affine, motion = phantom_mod.make_frames(p)
    img = nib.Nifti1Image(frames, affine)
    img.header.set_xyzt_units("mm", "sec")
    img.header["pixdim"][4] = p["frame_interval"]
    img.header.set_qform(affine, code=1)
    img.header.set_sform(affine, code=1)
    suffix = ".nii.gz" if str(output).endswith(".gz") else ".nii"
    with atomic_path(output) as tmp:
        staged = tmp.with_name(tmp.name + suffix)
        try:
            nib.save(img, str(staged))
            staged.replace(tmp)
        finally:
            staged.unlink(missing_ok=True)
    write_stage(truth, "phantom_truth", {**motion.to_arrays(), "affine": affine},
                config={"phantom": p}, sources=[output])
    return {"output": str(output), "truth": str(truth), "frames": int(p["frames"]),
            "shape": list(frames.shape[:3]), "voxels_frame0": int(frames[..., 0].sum())}


# ----------------------------------------------------------------------------- mesh
def surface_of(source: Path, config: dict, frame: int = 0, label: int | None = None):
    """The organ's triangle surface in world mm, from a mask frame or a mesh file, plus
    the raw (unsmoothed) marching-cubes surface the mesh quality is measured against."""
    if source.suffix.lower() in MESH_SUFFIXES:
        verts, tris = load_mesh_file(source)
        return verts, tris, (verts, tris), None
    seq = open_sequence(source, label=label, threshold=config["input"]["threshold"])
    mask = seq.frame(frame)
    smooth = config["mesh"]["smoothing"]
    verts, tris = mask_surface(mask, seq.affine, smooth, name=f"{source} frame {frame}")
    raw = mask_surface(mask, seq.affine, 0.0, name=str(source)) if smooth > 0 else (verts, tris)
    return verts, tris, raw, seq


def mesh_from(source: Path, config: dict, frame: int = 0, label: int | None = None):
    """Build the quad mesh of ``source``: returns (QuadMesh, quality record, sequence or None)."""
    m = config["mesh"]
    if m["edge_length"] <= 0 and m["vertices"] < m["min_vertices"]:
        raise BadInput(f"--vertices {m['vertices']}: below the minimum of {m['min_vertices']}")
    verts, tris, raw, seq = surface_of(source, config, frame, label)
    mesh, record = quad_remesh(verts, tris, vertices=m["vertices"], edge_length=m["edge_length"],
                               relax_iterations=m["relax_iterations"], name=str(source))
    if raw is not None and raw[0] is not verts:
        started = record["seconds"]
        record.update({k: v for k, v in quality(mesh, TriangleSurface(*raw)).items()
                       if k.startswith("surface_distance")})
        record["seconds"] = started
    if seq is not None:
        record["voxel_size_mm"] = [float(s) for s in seq.spacing]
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
    started = time.perf_counter()
    mesh, record, seq = mesh_from(source, config, frame, label)
    write_mesh(output, mesh, record, config, [source], seq)
    if export is not None:
        from bladder4d.io.export import export_mesh

        export_mesh(export, mesh)
    log.info("mesh: %d vertices, %d quads -> %s", record["vertices"], record["quads"], output)
    return {"output": str(output), **record, "seconds": time.perf_counter() - started}
