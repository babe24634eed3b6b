"""The feature stage: shape features at the tracked vertices of every frame -> features.h5."""

from __future__ import annotations

import json
import logging
import time
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from bladder4d.config import feature_options
from bladder4d.errors import BadInput
from bladder4d.features import covariance_features, geodesic_field, strain, working_voxel
from bladder4d.geometry import TriangleSurface
from bladder4d.io import open_sequence, read_stage, write_stage
from bladder4d.io.nifti import frame_files, frame_range
from bladder4d.io.stagefile import StageFile
from bladder4d.mesh import QuadMesh
from bladder4d.mesh.surface import solid_surface
from bladder4d.mesh.topology import LUMEN, fill_lumen
from bladder4d.pipeline.common import (
    Progress,
    check_outputs,
    checkpoint_to_continue,
    frame_times,
    time_unit,
    warnings_once,
)
from bladder4d.pipeline.mesh import mesh_frame, read_mesh

log = logging.getLogger("bladder4d")


def _read_points(path: Path) -> np.ndarray:
    """(N, 3) world mm from a text file of x y z rows (comma-separated for .csv)."""
    try:
        with warnings.catch_warnings():  # an empty file: numpy warns, then we refuse it
            warnings.simplefilter("ignore", UserWarning)
            pts = np.loadtxt(path, delimiter="," if str(path).endswith(".csv") else None,
                             ndmin=2)
    except ValueError as exc:
        raise BadInput(f"{path}: not a table of numbers ({exc})") from None
    if pts.shape[1] != 3 or len(pts) == 0:
        raise BadInput(f"{path}: expected rows of 3 columns x y z (mm)")
    return pts


def _points(source: Path, seq, track_path, mesh_path, points_path):
    """(trajectories (T, N, 3) mm, frame ids (T,), faces or None, the track file or None,
    the mesh's quality record or {})."""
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
        return traj, frame_ids, faces, tr, json.loads(tr.attrs.get("mesh_quality", "{}") or "{}")
    if points_path is not None:
        return _read_points(points_path)[None], np.array([0]), None, None, {}
    if mesh_path is not None:  # on the frame it was made from (mesh --frame K)
        mesh, quality = read_mesh(mesh_path, with_quality=True)
        frame = mesh_frame(mesh_path)
        if frame >= seq.n_frames:
            raise BadInput(f"{mesh_path}: made from frame {frame}, {source} has "
                           f"{seq.n_frames} frames")
        return mesh.vertices[None], np.array([frame]), mesh.faces, None, quality
    raise BadInput("give -t track.h5, or -m mesh.h5 / --points FILE for a single shape")


# the Laplace solve of a frame starts from the previous frame's solution, within segments of
# this many frames: segments are independent, so that worker processes give the numbers of one
FIELD_SEGMENT_FRAMES = 10


def feature_stage(source: Path, output: Path, config: dict, track_path: Path | None,
                  mesh_path: Path | None, points_path: Path | None, frames_text: str | None,
                  label: int | None, device: str = "cpu", progress: bool = True,
                  workers: int | None = None, resume: bool = False,
                  strict_resume: bool = True) -> dict:
    """The geodesic feature, thickness, covariance features and strain at the points of every
    selected frame, plus each frame's mask volume (mm^3) and, from a track, its contour
    error (mm) and mesh quality for the report. On a CPU, segments of
    :data:`FIELD_SEGMENT_FRAMES` run in up to ``workers`` processes (default: the thread
    bound, ``--threads``), one thread each: a sequence of several segments gives the same
    features for any ``--threads``.

    The finished segments are checkpointed in ``output.partial`` (at most every
    ``feature.checkpoint_seconds``); ``resume`` continues one made from the same inputs (content
    hashes), parameters and frames, with the numbers of an uninterrupted run (a segment is
    redone whole: its frames' Laplace solves start from each other). Another checkpoint is
    refused (``strict_resume``) or replaced with a warning."""
    from bladder4d.pipeline.parallel import segments

    started = time.perf_counter()
    checkpoint = output.with_name(output.name + ".partial")
    check_outputs([output, checkpoint], [source, track_path, mesh_path, points_path])
    sources = [source] + [p for p in (track_path, mesh_path, points_path) if p is not None]
    threshold = config["input"]["threshold"]
    seq = open_sequence(source, label=label, threshold=threshold)
    traj, frame_ids, faces, tr, quality = _points(source, seq, track_path, mesh_path,
                                                  points_path)
    lumen_mm = _lumen_of(quality)
    # one working grid for every frame, sized on the first tracked frame (the same for any
    # --frames), so that the frames' features differ by the shape alone
    voxel_mm = working_voxel(_organ_frame(seq, int(frame_ids[0]), lumen_mm), seq.affine,
                             radius_factor=config["feature"]["radius_factor"],
                             max_cells=config["feature"]["max_cells"])
    selected = list(frame_range(frames_text, len(frame_ids)))
    traj, frame_ids = traj[selected], frame_ids[selected]
    attrs = {"voxel_size_mm": [float(s) for s in seq.spacing], "working_voxel_mm": voxel_mm}
    rows = _resumed_rows(checkpoint, config, sources, frame_ids, resume=resume,
                         strict=strict_resume)
    parts = segments(range(len(frame_ids)), FIELD_SEGMENT_FRAMES)
    bar = Progress(len(frame_ids), "feature", progress, done=len(rows))
    last_checkpoint = time.perf_counter()

    def collect(row: tuple[int, dict]) -> None:
        nonlocal last_checkpoint
        rows[row[0]] = row[1]
        bar.update(int(frame_ids[row[0]]), f_mean=float(row[1]["geodesic"].mean()))
        if time.perf_counter() - last_checkpoint < config["feature"]["checkpoint_seconds"]:
            return
        finished = [i for part in parts if all(j in rows for j in part) for i in part]
        if finished:
            _write_checkpoint(checkpoint, rows, finished, frame_ids, config, sources, attrs)
            last_checkpoint = time.perf_counter()

    try:
        with warnings_once("feature"):
            _check_points(seq, int(frame_ids[0]), traj[0])
        # a segment partly done when the run stopped is redone whole (its warm starts)
        _compute_segments(seq, (source, label, threshold, config), parts, traj, frame_ids,
                          faces, device, lumen_mm, voxel_mm, workers, collect,
                          skip=lambda part: all(i in rows for i in part))
    finally:
        bar.close()
    data = _stacked(rows, len(frame_ids))
    data.update({"frames": frame_ids, "vertices": traj, "time": frame_times(seq, frame_ids)})
    if faces is not None:
        data["faces"] = faces
    if tr is not None:  # the tracking's quality travels on to the report
        data["track_error"] = tr["error"][selected]
        for key in ("error_back", "border_voxels"):  # absent in older tracks
            values = tr.data.get(f"diagnostics/{key}")
            if values is not None and len(values) == len(tr["error"]):
                data[f"track_{key}"] = values[selected]
        if "diagnostics/temporal_shift" in tr.data:  # smoothed over time
            data["track_temporal_shift"] = tr["diagnostics/temporal_shift"][selected]
        attrs["mesh_quality"] = json.loads(tr.attrs.get("mesh_quality", "{}"))
        for key in ("kernel_width_mm", "attachment_width_mm"):  # absent in older tracks
            if key in tr.attrs:
                attrs[f"track_{key}"] = float(tr.attrs[key])
    write_stage(output, "features", data, config=config, sources=sources, attrs=attrs,
                units={"time": time_unit(seq)})
    checkpoint.unlink(missing_ok=True)
    return {"output": str(output), "frames": len(frame_ids), "points": int(traj.shape[1]),
            "geodesic_mean": float(data["geodesic"].mean()),
            "radius_mm": float(data["radius"][0]),
            "seconds_per_frame": float(data["diagnostics/seconds"].mean()),
            "seconds": time.perf_counter() - started}


def check_feature_of_mesh_frame(seq, config: dict, mesh_path: Path) -> None:
    """Raise BadInput where the feature cannot be computed on the frame of the open sequence
    ``seq`` that ``mesh_path`` was made from (an organ thinner than the erosion, an inner
    boundary that reaches the sphere): that frame's field solved once, so that `run`
    refuses before the tracking's minutes rather than after them."""
    _, frame_ids, _, _, quality = _points(seq.name, seq, None, mesh_path, None)
    t = int(frame_ids[0])
    geodesic_field(_organ_frame(seq, t, _lumen_of(quality)), seq.affine,
                   **feature_options(config), name=f"{seq.name} frame {t}")


def _lumen_of(quality: dict) -> float | None:
    """The closing radius (mm) before a wall's lumen was filled for its mesh, from the mesh's
    quality record; None for an organ that is not a wall. A wall's features are those of the
    organ it bounds, as its mesh is: every frame is filled the same way."""
    repair = quality.get("topology_repair", {})
    return float(repair["radius_mm"]) if repair.get("operation") == LUMEN else None


def _compute_segments(seq, opened: tuple, parts: list, traj: np.ndarray,
                      frame_ids: np.ndarray, faces, device: str, lumen_mm: float | None,
                      voxel_mm: float | None, workers: int | None, collect, *,
                      skip=lambda part: False) -> None:
    """:func:`segment_features` of each segment of rows ``parts`` (but those ``skip`` says are
    done), each (row, values) given to ``collect``: in up to ``workers`` processes (default
    the thread bound) of one thread each on a CPU. ``opened``: (source, label, threshold,
    config), how a worker opens ``seq`` again."""
    from bladder4d.pipeline.parallel import run_segments, single_thread, thread_budget

    jobs = [(*opened, [(i, int(frame_ids[i]), traj[i]) for i in part], traj[0], faces, device,
             lumen_mm, voxel_mm) for part in parts if not skip(part)]
    threads = thread_budget() if workers is None else workers
    workers = min(threads, len(jobs)) if device == "cpu" else 1
    # one thread per segment where the sequence has several (resumed or not): the round-off,
    # and so the result, is then that of any --threads; a sequence of one segment takes all
    # threads
    with warnings_once("feature"), single_thread(len(parts) > 1 and device == "cpu"):
        if workers <= 1:
            for job in jobs:
                for row in segment_features(seq, *job[3:]):
                    collect(row)
        else:
            run_segments(_feature_job, jobs, expected=sum(len(job[4]) for job in jobs),
                         workers=workers, threads=1, on_result=collect)


def _stacked(rows: dict[int, dict], n: int) -> dict[str, np.ndarray]:
    """The rows 0..n-1 of per-frame values as arrays, one per key (frames first)."""
    out: dict[str, list] = {}
    for i in range(n):
        for key, value in rows[i].items():
            out.setdefault(key, []).append(value)
    return {k: np.asarray(v, dtype=np.float64) for k, v in out.items()}


def features_at(made: StageFile, points: np.ndarray, *, workers: int | None = None,
                progress: bool = False) -> dict[str, np.ndarray]:
    """The features of the features file ``made`` computed again, with its parameters and
    working grid, at other ``points`` (T, N, 3) mm of its frames (the true vertices of a
    phantom, to score what the tracking error does to the features). The sequence it was made
    from must be where it was. Returns arrays (T, ...) as the file's."""
    from bladder4d.pipeline.parallel import segments

    source = Path(json.loads(made.attrs["source"])[0])
    if not (source.exists() or frame_files(source)):
        raise BadInput(f"{made.path}: the sequence it was made from, {source}, is not found "
                       "(the features are computed again there)")
    config, frame_ids = made.config, made["frames"].astype(int)
    threshold = config["input"]["threshold"]
    seq = open_sequence(source, label=None, threshold=threshold)
    lumen_mm = _lumen_of(json.loads(made.attrs.get("mesh_quality", "{}") or "{}"))
    rows: dict[int, dict] = {}
    bar = Progress(len(frame_ids), "score", progress)

    def collect(row: tuple[int, dict]) -> None:
        rows[row[0]] = row[1]
        bar.update(int(frame_ids[row[0]]))

    try:
        _compute_segments(seq, (source, None, threshold, config),
                          segments(range(len(frame_ids)), FIELD_SEGMENT_FRAMES), points,
                          frame_ids, made.data.get("faces"), "cpu", lumen_mm,
                          float(made.attrs["working_voxel_mm"]), workers, collect)
    finally:
        bar.close()
    return _stacked(rows, len(frame_ids))


def _write_checkpoint(path: Path, rows: dict[int, dict], finished: list[int],
                      frame_ids: np.ndarray, config: dict, sources: list[Path],
                      attrs: dict) -> None:
    """The ``finished`` rows' values, and the frames they are rows of, in ``path``."""
    data = {key: np.asarray([rows[i][key] for i in finished]) for key in rows[finished[0]]}
    data.update({"checkpoint_rows": np.asarray(finished, dtype=np.int64), "frames": frame_ids})
    write_stage(path, "features", data, config=config, sources=sources, attrs=attrs,
                units={"checkpoint_rows": "index"})


def _resumed_rows(checkpoint: Path, config: dict, sources: list[Path], frame_ids: np.ndarray,
                  *, resume: bool, strict: bool) -> dict[int, dict]:
    """The rows (row -> values) of the checkpoint to continue (:func:`checkpoint_to_continue`:
    it must hold rows of these very frames); none where there is none."""
    ck = checkpoint_to_continue(
        checkpoint, "features", config, sources, resume=resume, strict=strict,
        other_frames=lambda made: None if np.array_equal(made["frames"], frame_ids)
        else "other frames")
    if ck is None:
        return {}
    keys = [k for k in ck.data if k not in ("checkpoint_rows", "frames")]
    rows = {int(r): {k: ck[k][n] for k in keys} for n, r in enumerate(ck["checkpoint_rows"])}
    log.info("resuming: %d of %d frames done (%s)", len(rows), len(frame_ids), checkpoint)
    return rows


def _check_points(seq, t: int, points: np.ndarray) -> None:
    """Points of another sequence show at the first frame: far from its surface."""
    far = TriangleSurface(*solid_surface(seq.frame(t), seq.affine)).distance(points).mean()
    if far > 2 * seq.spacing.max():
        raise BadInput(f"frame {t}: the points are {far:.1f} mm from the surface on average: "
                       "made from another sequence?")


def _organ_frame(seq, t: int, lumen_mm: float | None) -> np.ndarray:
    """Frame ``t``'s mask, a wall's lumen filled as its mesh's was (:func:`fill_lumen`)."""
    mask = seq.frame(t)
    if lumen_mm is not None:
        mask = fill_lumen(mask, seq.affine, lumen_mm, name=f"{seq.name} frame {t}")
    return mask


def segment_features(seq, config: dict, frames: list[tuple[int, int, np.ndarray]],
                     reference: np.ndarray, faces: np.ndarray | None, device: str,
                     lumen_mm: float | None = None,
                     working_voxel_mm: float | None = None) -> Iterator[tuple[int, dict]]:
    """(row, values) for each (row, frame, points (N, 3) mm) of a segment: the features at the
    points, the frame's mask volume and the Laplace diagnostics; the strain against the
    ``reference`` vertices where ``faces`` are given. Each Laplace solve starts from the
    previous frame's solution (consecutive frames differ little). ``lumen_mm``: the mask is
    a wall whose mesh was made with its lumen filled after a closing of that radius (mm);
    every frame is filled the same way (:func:`fill_lumen`). ``working_voxel_mm``: the
    feature's working voxel side for every frame (:func:`working_voxel`; None: each frame's
    own)."""
    mesh = QuadMesh(reference, faces) if faces is not None else None
    voxel_mm3 = float(np.prod(seq.spacing))
    field = None
    for row, t, points in frames:
        mask = _organ_frame(seq, t, lumen_mm)
        values = {"mask_volume": float(mask.sum()) * voxel_mm3}
        field = geodesic_field(mask, seq.affine, **feature_options(config),
                               working_voxel_mm=working_voxel_mm,
                               name=f"{seq.name} frame {t}", device=device, previous=field)
        values.update(field.sample(points))
        values.update({f"covariance/{k}": v for k, v in
                       covariance_features(points, config["feature"]["knn"]).items()})
        if mesh is not None:
            values.update(strain(mesh, points))
        values["radius"] = field.radius
        values.update({f"diagnostics/{k}": v for k, v in field.diagnostics.items()
                       if not isinstance(v, list)})
        yield row, values


def _feature_job(source: Path, label: int | None, threshold: float, *args) -> None:
    """In a worker process: :func:`segment_features` of one segment, each frame reported."""
    from bladder4d.pipeline.parallel import report, worker_sequence

    seq = worker_sequence(source, label, threshold)
    for row in segment_features(seq, *args):
        report(row)
