"""Stage drivers: files in -> pure functions -> files out. The CLI and ``run`` call these."""

from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path

import nibabel as nib
import numpy as np

from bladder4d import phantom as phantom_mod
from bladder4d.errors import BadInput
from bladder4d.geometry import TriangleSurface
from bladder4d.io import atomic_path, open_sequence, read_stage, write_stage
from bladder4d.io.atomic import refuse_input_as_output, writable_target
from bladder4d.io.nifti import frame_files, frame_range
from bladder4d.io.stagefile import sha256
from bladder4d.mesh import QuadMesh, load_mesh_file, quad_remesh
from bladder4d.mesh.remesh import quality
from bladder4d.mesh.surface import largest_component, solid_surface
from bladder4d.mesh.topology import describe_repair, organ_surface

log = logging.getLogger("bladder4d")

MESH_SUFFIXES = (".ply", ".obj", ".stl", ".vtk", ".vtu", ".off")


def check_outputs(outputs, inputs) -> None:
    """Before any work: every output is a new path or a regular file (a symlink is written
    through), and none is one of the inputs or inside an input folder of frames."""
    for out in outputs:
        if out is not None:
            writable_target(out)
    expanded = []
    for source in inputs:
        files = frame_files(source) if source is not None else None
        expanded += [source] + (files or [])
    refuse_input_as_output(outputs, expanded)


# ----------------------------------------------------------------------------- phantom
def make_phantom(output: Path, truth: Path, config: dict, source: Path | None = None,
                 motion: str = "breathing", label: int | None = None) -> dict:
    """Write a phantom 4D NIfTI and its ground-truth motion file.

    Without ``source``: the analytic bladder-like phantom of ``[phantom]``. With ``source`` (a
    mask, frame 0 of it, or ``label`` of a label map): that organ moved by the ``motion``
    preset of :data:`bladder4d.phantom.MOTIONS`, on the source's own grid (cropped to the
    organ's reach), for ``[phantom]`` frames and period.
    """
    p = config["phantom"]
    check_outputs([output, truth], [source])
    if Path(output).resolve() == Path(truth).resolve():
        raise BadInput(f"{truth}: the truth file would overwrite the sequence; give --truth")
    if source is None:
        if min(p["shape"]) < 16:
            raise BadInput("phantom: need a grid of at least 16 voxels a side")
        frames, affine, known = phantom_mod.make_frames(p)
        sources = [output]
    else:
        if motion not in phantom_mod.MOTIONS:
            raise BadInput(f"--motion {motion}: choose from {', '.join(phantom_mod.MOTIONS)}")
        seq = open_sequence(source, label=label, threshold=config["input"]["threshold"])
        solid, _, _ = _organ(seq, config, 0, source)
        known = phantom_mod.organ_motion(solid, seq.affine, motion, p["frames"], p["period"])
        frames, affine = phantom_mod.moving_frames(solid, seq.affine, known)
        sources = [source, output]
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
    write_stage(truth, "phantom_truth", {**known.to_arrays(), "affine": affine},
                config={"phantom": p}, sources=sources,
                attrs={"motion": motion if source is not None else "phantom"})
    return {"output": str(output), "truth": str(truth), "frames": int(p["frames"]),
            "shape": list(frames.shape[:3]), "voxels_frame0": int(frames[..., 0].sum())}


# ----------------------------------------------------------------------------- mesh
def _organ(seq, config: dict, frame: int, source: Path, topology: str | None = None):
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
    solid, (verts, tris), repair = _organ(seq, config, frame, source, topology)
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


# ----------------------------------------------------------------------------- track
def _progress(total: int, desc: str, enabled: bool):
    from tqdm import tqdm

    # disable=None: tqdm shows the bar only on a terminal (clean logs in pipelines and on clusters)
    return tqdm(total=total, desc=desc, unit="frame", disable=None if enabled else True,
                file=sys.stderr,
                dynamic_ncols=True, leave=False)


def track_stage(source: Path, output: Path, config: dict, mesh_path: Path | None,
                frames_text: str | None, label: int | None, resume: bool,
                progress: bool = True, device: str = "cpu", strict_resume: bool = True) -> dict:
    """Track ``source`` into ``output``. ``resume`` continues the checkpoint
    ``output.partial`` when it was made from the same inputs (content hashes), parameters
    and frames; another checkpoint is refused (``strict_resume``) or replaced with a warning.
    """
    from bladder4d.tracking.sequence import TrackState, track

    started = time.perf_counter()
    checkpoint = output.with_name(output.name + ".partial")
    check_outputs([output, checkpoint], [source, mesh_path])
    seq = open_sequence(source, label=label, threshold=config["input"]["threshold"])
    frames = frame_range(frames_text, seq.n_frames)
    if len(frames) < 2:
        raise BadInput(f"{source}: {len(frames)} frame(s) selected; tracking needs at least 2")
    if mesh_path is not None:
        mesh = read_mesh(mesh_path)
        mesh_record = {}
    else:
        mesh, mesh_record, _ = mesh_from(source, config, frames[0], label)
    sources = [source] + ([mesh_path] if mesh_path else [])
    state = None
    ck = read_stage(checkpoint, "track") if resume and checkpoint.exists() else None
    foreign = ck is not None and _foreign_checkpoint(ck, config, sources, frames)
    if foreign and strict_resume:
        raise BadInput(f"{checkpoint}: a checkpoint of {foreign}; delete it (or rerun "
                       "without --resume) to start afresh")
    if foreign:
        log.warning("%s: a checkpoint of %s; starting afresh", checkpoint, foreign)
    elif ck is not None:
        state = TrackState(list(ck["frames"].astype(int)), list(ck["trajectories"]),
                           {k.split("/", 1)[1]: list(v) for k, v in ck.data.items()
                            if k.startswith("diagnostics/")}, ck.data.get("momenta"),
                           list(ck["affine_start"]))
        mesh = QuadMesh(ck["trajectories"][0], ck["faces"])
        log.info("resuming from frame %d (%s)", state.frames[-1] + 1, checkpoint)
    elif checkpoint.exists() and not resume:
        log.warning("%s: an unfinished run exists; --resume continues it", checkpoint)

    bar = _progress(len(frames), "track", progress)
    bar.update(len(state.frames) if state else 0)

    def on_frame(st: TrackState) -> None:
        bar.update(1)
        bar.set_postfix(frame=st.frames[-1], error_mm=f"{st.diagnostics['error'][-1]:.3f}")
        if len(st.frames) % config["track"]["checkpoint_every"] == 0:
            _write_track(checkpoint, st, mesh, seq, config, sources, mesh_record)

    try:
        state = track(seq, mesh, frames, config, state, on_frame, device)
    finally:
        bar.close()
    _write_track(output, state, mesh, seq, config, sources, mesh_record)
    checkpoint.unlink(missing_ok=True)
    err = np.array(state.diagnostics["error"])
    return {"output": str(output), "frames": len(state.frames), "vertices": len(mesh.vertices),
            "error_mean_mm": float(err[1:].mean()), "error_last_mm": float(err[-1]),
            "error_max_mm": float(np.max(state.diagnostics["error_max"])),
            "inverted_quads": int(np.sum(state.diagnostics["inverted_quads"])),
            "seconds_per_frame": float(np.mean(state.diagnostics["seconds"][1:])),
            "seconds": time.perf_counter() - started}


def _foreign_checkpoint(ck, config: dict, sources: list[Path], frames: range) -> str | None:
    """Why checkpoint ``ck`` cannot be continued here (None when it can): it must come from
    the same input files (content hashes), parameters and first frames."""
    if ck.attrs.get("config") != json.dumps(config, sort_keys=True):
        return "a run with other parameters"
    if ck.attrs.get("source_sha256") != json.dumps([sha256(s) for s in sources]):
        return "another input (sequence or mesh: their content differs)"
    done = [int(t) for t in ck["frames"]]
    if done != list(frames[: len(done)]):
        return f"other frames ({done[0]}..{done[-1]})"
    return None


def _write_track(path, state, mesh, seq, config, sources, mesh_record):
    data = {"trajectories": np.stack(state.trajectories), "faces": mesh.faces,
            "frames": np.array(state.frames, dtype=np.int64), "affine": seq.affine,
            "grid_shape": np.array(seq.shape), "time": _times(seq, state.frames)}
    for key, values in state.diagnostics.items():
        data[f"diagnostics/{key}"] = np.array(values)
    data["error"] = data["diagnostics/error"]  # the contract's /error: mean contour distance
    data["affine_start"] = np.stack(state.affines)
    if state.momenta is not None:
        data["momenta"] = state.momenta
    write_stage(path, "track", data, config=config, sources=sources,
                attrs={"mesh_quality": mesh_record, "n_frames_sequence": seq.n_frames})


def _times(seq, frames) -> np.ndarray:
    """Frame times in s (header interval), or frame indices when the header gives no unit."""
    step = seq.frame_interval if seq.frame_interval else 1.0
    return np.asarray(frames, dtype=np.float64) * step


# ----------------------------------------------------------------------------- score
def score_stage(track_path: Path, truth_path: Path, output: Path | None) -> dict:
    check_outputs([output], [track_path, truth_path])
    tr = read_stage(track_path, "track")
    truth = read_stage(truth_path, "phantom_truth")
    tracked = json.loads(tr.attrs.get("source_sha256", "[]"))[:1]
    if tracked and tracked[0] not in json.loads(truth.attrs.get("source_sha256", "[]")):
        raise BadInput(f"{truth_path}: the truth of another sequence (the track was made from "
                       f"{json.loads(tr.attrs['source'])[0]}, whose content differs)")
    motion = phantom_mod.Motion.from_arrays(truth.data)
    traj, frames = tr["trajectories"], tr["frames"].astype(int)
    if frames.max() >= motion.n_frames:
        raise BadInput(f"{truth_path}: has {motion.n_frames} frames, the track reaches frame "
                       f"{frames.max()}: not this sequence's truth")
    reference = motion.inverse(traj[0], int(frames[0])) if frames[0] else traj[0]
    true = np.stack([motion.forward(reference, int(t)) for t in frames])
    err = np.linalg.norm(traj - true, axis=-1)
    data = {"frames": frames, "vertex_error_mean": err.mean(1), "vertex_error_max": err.max(1)}
    if output is not None:
        write_stage(output, "score", data, sources=[track_path, truth_path])
    return {"output": str(output) if output else None,
            "vertex_error_mean_mm": float(err.mean()), "vertex_error_worst_frame_mean_mm":
            float(err.mean(1).max()), "vertex_error_max_mm": float(err.max()),
            "per_frame_mean_mm": [round(float(x), 4) for x in err.mean(1)]}


# ----------------------------------------------------------------------------- feature
def feature_stage(source: Path, output: Path, config: dict, track_path: Path | None,
                  mesh_path: Path | None, points_path: Path | None, frames_text: str | None,
                  label: int | None, device: str = "cpu", progress: bool = True) -> dict:
    from bladder4d.features import covariance_features, geodesic_field, strain

    started = time.perf_counter()
    check_outputs([output], [source, track_path, mesh_path, points_path])
    seq = open_sequence(source, label=label, threshold=config["input"]["threshold"])
    faces = None
    if track_path is not None:
        tr = read_stage(track_path, "track")
        traj, frame_ids, faces = tr["trajectories"], tr["frames"].astype(int), tr["faces"]
        if tuple(tr["grid_shape"]) != seq.shape or not np.allclose(tr["affine"], seq.affine,
                                                                   atol=1e-4):
            raise BadInput(f"{track_path}: made from another sequence (grid or affine differs "
                           f"from {source})")
        if frame_ids.max() >= seq.n_frames:
            raise BadInput(f"{track_path}: tracks frame {frame_ids.max()}, {source} has "
                           f"{seq.n_frames} frames")
    elif mesh_path is not None or points_path is not None:
        if points_path is not None:
            pts = np.loadtxt(points_path, delimiter="," if str(points_path).endswith(".csv")
                             else None, ndmin=2)
            if pts.shape[1] != 3:
                raise BadInput(f"{points_path}: expected 3 columns x y z (mm)")
        else:
            mesh = read_mesh(mesh_path)
            pts, faces = mesh.vertices, mesh.faces
        traj, frame_ids = pts[None], np.array([0])
    else:
        raise BadInput("give -t track.h5, or -m mesh.h5 / --points FILE for a single shape")
    selected = frame_range(frames_text, len(frame_ids))
    traj, frame_ids = traj[list(selected)], frame_ids[list(selected)]
    reference = QuadMesh(traj[0], faces) if faces is not None else None
    out: dict[str, list] = {}
    bar = _progress(len(frame_ids), "feature", progress)
    field = None
    try:
        for i, t in enumerate(frame_ids):
            name = f"{source} frame {t}"
            mask = seq.frame(int(t))
            if i == 0:  # points of another sequence show at the first frame
                mask = largest_component(mask, name)  # cleaned (and warned) once, for both
                surface = TriangleSurface(*solid_surface(mask, seq.affine))
                far = surface.distance(traj[i]).mean()
                if far > 2 * seq.spacing.max():
                    raise BadInput(f"frame {t}: the points are {far:.1f} mm from the surface "
                                   "on average: made from another sequence?")
            # warm start: the previous frame's Laplace solution is the initial guess
            field = geodesic_field(mask, seq.affine, config["feature"], name, device,
                                   previous=field)
            values = field.sample(traj[i])
            values.update({f"covariance/{k}": v for k, v in
                           covariance_features(traj[i], config["feature"]["knn"]).items()})
            if reference is not None:
                values.update(strain(reference, traj[i]))
            values["radius"] = field.radius
            for key, value in field.diagnostics.items():
                if not isinstance(value, list):
                    values[f"diagnostics/{key}"] = value
            for key, value in values.items():
                out.setdefault(key, []).append(value)
            bar.update(1)
            bar.set_postfix(frame=int(t), f_mean=f"{values['geodesic'].mean():.3f}")
    finally:
        bar.close()
    data = {k: np.asarray(v, dtype=np.float64) for k, v in out.items()}
    data["frames"] = frame_ids
    data["vertices"] = traj
    data["time"] = _times(seq, frame_ids)
    if faces is not None:
        data["faces"] = faces
    sources = [source] + [p for p in (track_path, mesh_path, points_path) if p is not None]
    write_stage(output, "features", data, config=config, sources=sources)
    return {"output": str(output), "frames": len(frame_ids), "points": int(traj.shape[1]),
            "geodesic_mean": float(data["geodesic"].mean()),
            "radius_mm": float(data["radius"][0]),
            "seconds_per_frame": float(data["diagnostics/seconds"].mean()),
            "seconds": time.perf_counter() - started}


# ----------------------------------------------------------------------------- run
def run_all(source: Path, outdir: Path, config: dict, label: int | None, force: bool,
            progress: bool = True) -> dict:
    """mesh -> track -> feature -> correlate into ``outdir``; a stage whose output exists and
    was made from the same inputs and parameters is skipped (``force`` redoes it)."""
    from bladder4d.analysis.report import correlate_stage
    from bladder4d.io.stagefile import same_inputs

    mesh_h5, track_h5, feat_h5 = outdir / "mesh.h5", outdir / "track.h5", outdir / "features.h5"
    check_outputs([mesh_h5, track_h5, feat_h5], [source])
    open_sequence(source, label=label, threshold=config["input"]["threshold"])  # before mkdir
    writable_target(outdir, kind="folder")
    try:
        outdir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BadInput(f"{outdir}: cannot create the output folder ({exc.strerror})") from None
    done: dict[str, str] = {}

    def fresh(path, stage, sources):
        ok = not force and same_inputs(path, stage, config, sources)
        done[stage] = "skipped (up to date)" if ok else "computed"
        return ok

    if not fresh(mesh_h5, "mesh", [source]):
        mesh_stage(source, mesh_h5, config, 0, label, None)
    if not fresh(track_h5, "track", [source, mesh_h5]):
        # a run killed mid-track continues its checkpoint when it is of these inputs
        track_stage(source, track_h5, config, mesh_h5, None, label, True, progress,
                    strict_resume=False)
    if not fresh(feat_h5, "features", [source, track_h5]):
        feature_stage(source, feat_h5, config, track_h5, None, None, None, label, "cpu", progress)
    summary = correlate_stage([feat_h5], outdir / "correlate", "geodesic",
                              config["correlate"]["reference"], config["correlate"]["ring"])
    done["correlation"] = "computed"
    tr = read_stage(track_h5, "track")
    return {"output": str(outdir), "stages": done, "frames": int(len(tr["frames"])),
            "tracking_error_mean_mm": float(np.mean(tr["error"][1:])),
            "min_correlation": summary["min_correlation"],
            "report": str(outdir / "correlate" / "report.html")}
