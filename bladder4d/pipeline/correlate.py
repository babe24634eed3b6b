"""The correlate stage: curves, phases, pictures, a 4D VTU series and a report per subject."""

from __future__ import annotations

import csv
import os
import time
from pathlib import Path

import numpy as np

from bladder4d.analysis import plots
from bladder4d.analysis.correlation import (
    pearson_over_time,
    phases,
    regional_curve,
    stable_and_deforming,
)
from bladder4d.analysis.report import write_report
from bladder4d.errors import BadInput
from bladder4d.geometry import signed_volume
from bladder4d.io import atomic_path, read_stage, write_stage
from bladder4d.io.atomic import (
    atomic_folder,
    refuse_input_as_output,
    writable_target,
)
from bladder4d.io.series import write_series
from bladder4d.io.stagefile import StageFile
from bladder4d.mesh import QuadMesh

PER_VERTEX_SKIP = ("vertices", "faces", "frames", "time", "radius", "l0", "l1")


def feature_maps(stage: StageFile) -> dict[str, np.ndarray]:
    """Every (T, N) feature dataset of a features file, by name."""
    n = stage["vertices"].shape[1]
    return {k: v for k, v in stage.data.items()
            if not k.startswith("diagnostics/") and k not in PER_VERTEX_SKIP
            and v.ndim == 2 and v.shape[1] == n}


def resolve_vertices(mesh_vertices: np.ndarray, ids: tuple[int, ...],
                     points: tuple[tuple[float, float, float], ...], path: Path) -> list[int]:
    n = len(mesh_vertices)
    chosen = []
    for i in ids:
        if not 0 <= i < n:
            raise BadInput(f"{path}: --vertex {i} out of range (mesh has {n} vertices)")
        chosen.append(int(i))
    scale = np.ptp(mesh_vertices, axis=0).max()
    for p in points:
        d = np.linalg.norm(mesh_vertices - np.asarray(p), axis=1)
        if d.min() > 0.25 * scale:
            raise BadInput(f"{path}: --point {p} is {d.min():.1f} mm from the mesh")
        chosen.append(int(d.argmin()))
    return chosen


def read_features(path: Path, feature: str, reference: int, vertex_ids=(), points=()
                  ) -> StageFile:
    """A features file checked for what correlating it needs (BadInput naming the file)."""
    stage = read_stage(path, "features")
    maps = feature_maps(stage)
    if feature not in maps:
        raise BadInput(f"{path}: no feature '{feature}' (has {', '.join(sorted(maps))})")
    n_frames = len(stage["frames"])
    if not 0 <= reference < n_frames:
        raise BadInput(f"{path}: --reference {reference}, but the file has {n_frames} frames")
    resolve_vertices(stage["vertices"][0], vertex_ids, points, path)
    return stage


def correlate_subject(stage: StageFile, outdir: Path, feature: str, reference: int, ring: int,
                      vertex_ids=(), points=()) -> dict:
    """Curves, regional evolution, pictures, VTU series and report of one features file,
    written into ``outdir`` (an existing folder)."""
    started = time.perf_counter()
    path = stage.path
    maps = feature_maps(stage)
    n_frames = len(stage["frames"])
    time_s = stage["time"]
    vertices = stage["vertices"]
    faces = stage.data.get("faces")
    curves = {name: pearson_over_time(m, reference) for name, m in maps.items()}
    volume = (np.array([signed_volume(v, np.concatenate([faces[:, [0, 1, 2]],
                                                        faces[:, [0, 2, 3]]]))
                        for v in vertices]) if faces is not None else None)
    phase = phases(curves[feature], volume)
    phase_frames = {"rest": reference, "max inspiration": phase["inspiration"],
                    "max expiration": phase["expiration"]}
    mesh = QuadMesh(vertices[0], faces) if faces is not None else None
    chosen = resolve_vertices(vertices[0], vertex_ids, points, path)
    stable, deforming = stable_and_deforming(maps[feature])
    regions = {f"vertex {i}": i for i in chosen}
    regions.update({f"most stable (vertex {stable})": stable,
                    f"most deforming (vertex {deforming})": deforming})
    regional = {name: regional_curve(maps[feature], mesh.ring(v, ring) if mesh else
                                     np.array([v])) for name, v in regions.items()}
    data = {f"correlation/{k}": v for k, v in curves.items()}
    data.update({f"regional/{k}": v for k, v in regional.items()})
    data.update({"frames": stage["frames"], "time": time_s})
    write_stage(outdir / "correlation.h5", "correlation", data, sources=[path],
                config=stage.config, attrs={"phases": phase_frames, "feature": feature})
    with atomic_path(outdir / "correlation.csv") as tmp, open(tmp, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["frame", "time_s", *curves])
        for i, t in enumerate(stage["frames"]):
            writer.writerow([int(t), f"{time_s[i]:.6g}", *(f"{curves[k][i]:.8g}" for k in curves)])
    label = "time (s)" if stage.config.get("phantom") or np.any(time_s != stage["frames"]) \
        else "frame"
    pngs = [plots.correlation_plot(outdir / "correlation.png", time_s, curves, label),
            plots.regional_plot(outdir / "regional.png", time_s, regional, feature, label)]
    if faces is not None:
        pngs.append(plots.mesh_maps(outdir / "maps.png", vertices, faces, phase_frames,
                                    maps[feature], feature))
        write_series(outdir / "series", vertices, faces, maps, time_s)
    corr = curves[feature]
    summary = {
        "output": str(outdir), "frames": n_frames, "vertices": int(vertices.shape[1]),
        "feature": feature, "min_correlation": float(np.nanmin(corr)) if np.isfinite(corr).any()
        else None, "min_correlation_frame": int(np.nanargmin(corr)) if np.isfinite(corr).any()
        else None, "phases": phase_frames, "stable_vertex": stable,
        "deforming_vertex": deforming, "seconds": time.perf_counter() - started,
    }
    if n_frames == 1:
        summary["note"] = "one frame: the correlation of a frame with itself is 1 by definition"
    write_report(outdir / "report.html", path, summary, pngs, stage)
    return summary


def compare_subjects(summaries: list[dict], curves: list[np.ndarray], names: list[str],
                     outdir: Path) -> Path:
    """Inter-subject distances |min r_a - min r_b| of the correlation curves (CSV + heatmap)."""
    mins = np.array([np.nanmin(c) if np.isfinite(c).any() else np.nan for c in curves])
    matrix = np.abs(mins[:, None] - mins[None, :])
    with atomic_path(outdir / "subjects.csv") as tmp, open(tmp, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["subject", *names])
        for name, row in zip(names, matrix, strict=True):
            writer.writerow([name, *(f"{x:.6g}" for x in row)])
    plots.heatmap(outdir / "subjects.png", matrix, names,
                  "Inter-subject distance |min r_a - min r_b|")
    return outdir / "subjects.csv"


# files of a correlate output folder: one of them marks a folder this stage may replace
OWN_FILES = ("correlation.h5", "correlation.csv", "report.html", "subjects.csv",
             "subjects.png")


def _check_outdir(outdir: Path, paths: list[Path]) -> None:
    """The output folder is replaced as a whole: it must be new, empty or an earlier
    correlate output, and hold none of the inputs."""
    refuse_input_as_output([outdir], paths)
    writable_target(outdir, kind="folder")
    real = os.path.realpath(outdir)
    for p in paths:
        if os.path.realpath(p).startswith(real + os.sep):
            raise BadInput(f"{outdir}: holds the input {p}, and the output folder is replaced "
                           "as a whole; choose another folder with -o")
    if outdir.is_dir() and any(outdir.iterdir()) and not any(
            (outdir / name).exists() for name in OWN_FILES):
        raise BadInput(f"{outdir}: a folder that is not an earlier correlate output (it would "
                       "be replaced as a whole); choose a new folder with -o")


def correlate_stage(paths: list[Path], outdir: Path, feature: str, reference: int, ring: int,
                    vertex_ids=(), points=()) -> dict:
    """Correlate one features file, or several (one subfolder each and a comparison), into
    ``outdir``. Every input is checked before anything is written, and the folder is
    written whole: a temporary folder beside it, renamed onto it when complete."""
    stages = [read_features(p, feature, reference, vertex_ids, points) for p in paths]
    _check_outdir(outdir, paths)
    with atomic_folder(outdir) as folder:
        if len(paths) == 1:
            summary = correlate_subject(stages[0], folder, feature, reference, ring,
                                        vertex_ids, points)
            return {**summary, "output": str(outdir)}
        names = [p.parent.name if p.stem in ("features",) else p.stem for p in paths]
        if len(set(names)) != len(names):
            names = [f"{i}_{n}" for i, n in enumerate(names)]
        summaries, curves = [], []
        for name, stage in zip(names, stages, strict=True):
            (folder / name).mkdir()
            summaries.append(correlate_subject(stage, folder / name, feature, reference, ring,
                                               vertex_ids, points))
            curves.append(read_stage(folder / name / "correlation.h5", "correlation")
                          [f"correlation/{feature}"])
        compare_subjects(summaries, curves, names, folder)
    return {"output": str(outdir), "subjects": names,
            "min_correlation": {n: s["min_correlation"] for n, s in zip(names, summaries,
                                                                         strict=True)}}
