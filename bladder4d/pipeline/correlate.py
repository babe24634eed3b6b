"""The correlate stage: curves, phases, pictures, a 4D VTU series and a report per subject."""

from __future__ import annotations

import csv
import json
import os
import time
from pathlib import Path

import numpy as np

from bladder4d.analysis import plots
from bladder4d.analysis.correlation import (
    breathing_phases,
    distinct_curves,
    least_correlated,
    pearson_over_time,
    regional_curve,
    spread_over_vertices,
    stable_and_deforming,
)
from bladder4d.analysis.report import write_report, write_subjects_report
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
from bladder4d.pipeline.score import TRUTH_SCORES, against_truth
from bladder4d.tracking.sequence import contour_tolerance

PER_VERTEX_SKIP = ("vertices", "faces", "frames", "time", "radius", "l0", "l1",
                   "mask_volume", "track_error", "track_error_back", "track_border_voxels",
                   "track_temporal_shift")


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


STRAIN_TYPE = {"strain": 0.0, "area_ratio": 1.0, "elongation": 1.0}  # and their rest values


def time_axis(stage: StageFile) -> tuple[np.ndarray, str]:
    """(T,) times of a stage file and their unit, "s" or "frame" (from the ``units``
    attribute; a file without one: frame numbers when the times equal them)."""
    times = stage["time"]
    unit = stage.units.get("time") or ("frame" if np.array_equal(times, stage["frames"])
                                       else "s")
    return times, unit


def subject_names(paths: list[Path]) -> list[str]:
    """Short distinct names of features files: the folder of ``.../SUBJECT/features.h5``
    (the file's stem otherwise), with more of the path where two would be the same."""
    parts = []
    for p in paths:
        path = Path(os.path.abspath(p))
        parts.append([*path.parent.parts[1:]] + ([] if path.stem == "features" else [path.stem]))
    for depth in range(1, max(len(x) for x in parts) + 1):
        names = ["-".join(x[-depth:]) for x in parts]
        if len(set(names)) == len(names):
            return names
    return [f"{i}-{name}" for i, name in enumerate(names)]


def correlate_subject(stage: StageFile, outdir: Path, feature: str, reference: int, ring: int,
                      vertex_ids=(), points=(), truth_error: np.ndarray | None = None,
                      truth_scores: dict | None = None,
                      self_check: list[dict] | None = None) -> dict:
    """Curves, regional evolution, phases, pictures, VTU series and report of one features
    file, written into ``outdir`` (an existing folder). ``truth_error`` (T,) mm: the mean
    vertex error against a phantom's known motion; ``truth_scores``: its worst frame's parts
    across and along the surface and what it does to the strain (``score``'s
    ``vertex_error_across_mm``, ``vertex_error_along_mm``, ``strain_error_relative`` and
    ``strain_error_mean``). ``self_check``: the scores of `run --self-check`, one dict a
    motion."""
    started = time.perf_counter()
    path = stage.path
    maps = feature_maps(stage)
    n_frames = len(stage["frames"])
    times, unit = time_axis(stage)
    label = "time (s)" if unit == "s" else "frame"
    vertices = stage["vertices"]
    faces = stage.data.get("faces")
    curves = {name: pearson_over_time(m, reference) for name, m in maps.items()
              if name not in STRAIN_TYPE}
    shown, left_out = distinct_curves(curves, first=feature)
    deformation = {name: spread_over_vertices(maps[name] - rest)
                   for name, rest in STRAIN_TYPE.items() if name in maps}
    volumes = {}  # the first one gives the phases
    if "mask_volume" in stage.data:
        volumes["mask volume (voxel count x voxel volume)"] = stage["mask_volume"]
    if faces is not None:
        triangles = np.concatenate([faces[:, [0, 1, 2]], faces[:, [0, 2, 3]]])
        volumes["tracked mesh volume"] = np.array([signed_volume(v, triangles)
                                                   for v in vertices])
    phase_source = next(iter(volumes), None)
    found, left_out = (breathing_phases(volumes[phase_source], reference) if phase_source
                       else ({}, {}))
    phase_frames = {"rest": reference, **found}
    # where the feature's pattern changed most, whether or not the volume shows a phase
    changed = least_correlated(curves[feature], reference) if feature in curves else None
    if changed is not None and changed not in phase_frames.values():
        phase_frames["lowest correlation"] = changed
    mesh = QuadMesh(vertices[0], faces) if faces is not None else None
    chosen = resolve_vertices(vertices[0], vertex_ids, points, path)
    stable, deforming = stable_and_deforming(maps[feature])
    regions = {f"vertex_{i}": (i, f"vertex {i}") for i in chosen}
    regions["most_stable"] = (stable, f"most stable (vertex {stable})")
    regions["most_deforming"] = (deforming, f"most deforming (vertex {deforming})")
    regional = {key: regional_curve(maps[feature], mesh.ring(v, ring) if mesh else
                                    np.array([v])) for key, (v, _) in regions.items()}
    data = {f"correlation/{k}": v for k, v in curves.items()}
    data.update({f"regional/{k}": v for k, v in regional.items()})
    for name, (mean, spread) in deformation.items():
        data[f"deformation/{name}_mean"], data[f"deformation/{name}_sd"] = mean, spread
    if "mask_volume" in stage.data:
        data["mask_volume"] = stage["mask_volume"]
    if truth_error is not None:
        data["truth_error"] = truth_error
    data.update({"frames": stage["frames"], "time": times})
    descriptions = {f"regional/{k}": f"mean {feature} over {text} and its {ring}-ring, "
                    "divided by its reference value" for k, (_, text) in regions.items()}
    descriptions.update({f"deformation/{n}_mean": f"{n} minus its rest value "
                         f"{STRAIN_TYPE[n]:g}, mean over the vertices" for n in deformation})
    descriptions.update({f"deformation/{n}_sd": f"{n}: standard deviation over the vertices"
                         for n in deformation})
    # the phases' rows of the stage file, by their frame numbers for the reader (a run of
    # --frames A:B, or one with a frame left out, does not count from 0 by 1)
    frames = stage["frames"]
    phase_numbers = {name: int(frames[row]) for name, row in phase_frames.items()}
    write_stage(outdir / "correlation.h5", "correlation", data, sources=[path],
                config=stage.config, units={"time": unit},
                attrs={"phases": phase_numbers, "feature": feature,
                       "phases_from": phase_source or "none (no volume)",
                       "descriptions": descriptions})
    with atomic_path(outdir / "correlation.csv") as tmp, open(tmp, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["frame", *(["time_s"] if unit == "s" else []), *curves])
        for i, t in enumerate(stage["frames"]):
            writer.writerow([int(t), *([f"{times[i]:.6g}"] if unit == "s" else []),
                             *(f"{curves[k][i]:.8g}" for k in curves)])
    figures = [(plots.correlation_plot(outdir / "correlation.png", times, shown, label,
                                       feature, deformation),
                "Pearson correlation of each frame's feature map with frame "
                f"{int(frames[reference])}'s. "
                f"Top: the {feature} feature on its own scale. Middle: against the other "
                "features" + (f" (not shown: {'; '.join(f'{k}, {v}' for k, v in left_out.items())})"
                              if left_out else "") + ". Bottom: strain-type features as their "
                "change from rest, mean and spread over the vertices."),
               (plots.regional_plot(outdir / "regional.png", times,
                                    {regions[k][1]: v for k, v in regional.items()}, feature,
                                    label),
                f"The {feature} feature around chosen vertices (mean over the vertex and its "
                f"{ring}-ring), divided by its value at frame {int(frames[reference])}.")]
    if volumes:
        error = stage.data.get("track_error")
        spacing = stage.attrs.get("voxel_size_mm")
        tolerance = contour_tolerance(json.loads(spacing)) if spacing else None
        figures.append((plots.quality_plot(outdir / "quality.png", times, label, volumes,
                                           {k: v for k, v in phase_frames.items()
                                            if k != "rest"}, error, tolerance, truth_error,
                                           frame_numbers=frames),
                        "Top: the organ's volume; the phases are its smallest (max "
                        "inspiration) and largest (max expiration) mask volume other than the "
                        "reference frame, where it differs from the reference's by more than "
                        "the volume's frame-to-frame noise would make it, and the frame where the "
                        f"{feature} feature correlates least with the reference. Bottom: the "
                        "tracking's mean distance to each frame's "
                        "contour, with half a voxel marked"
                        + (", and the mean vertex error against the known motion."
                           if truth_error is not None else ".")))
    if faces is not None:
        figures.append((plots.mesh_maps(outdir / "maps.png", vertices, faces, phase_frames,
                                        maps[feature], feature, frame_numbers=frames),
                        f"The {feature} feature on the tracked mesh at the rest frame and the "
                        "phases, from the front and the back (world mm, RAS+: R right, A "
                        "anterior, S superior), and its difference to the rest."))
        write_series(outdir / "series", vertices, faces, maps, times)
    corr = curves[feature]
    summary = {
        "output": str(outdir), "frames": n_frames, "vertices": int(vertices.shape[1]),
        "feature": feature, "time_unit": unit,
        "min_correlation": float(np.nanmin(corr)) if np.isfinite(corr).any() else None,
        "min_correlation_frame": (int(frames[np.nanargmin(corr)]) if np.isfinite(corr).any()
                                  else None),
        "phases": phase_numbers, "phases_from": phase_source, "phases_left_out": left_out,
        "stable_vertex": stable,
        "deforming_vertex": deforming, "seconds": time.perf_counter() - started,
    }
    if self_check is not None:  # `run --self-check`: tracking scored on this anatomy
        summary["self_check"] = self_check
    if truth_error is not None:  # against a phantom's known motion (`run --truth`)
        summary["vertex_error_worst_frame_mean_mm"] = float(np.max(truth_error))
        summary.update(truth_scores or {})
    if n_frames == 1:
        summary["note"] = "one frame: the correlation of a frame with itself is 1 by definition"
    write_report(outdir / "report.html", stage, summary, figures, times, unit, corr,
                 truth_error, truth_scores)
    return summary


def compare_subjects(stages: list[StageFile], summaries: list[dict], names: list[str],
                     feature: str, outdir: Path) -> Path:
    """Several subjects side by side: their correlation curves on one plot, a table (CSV and
    a top-level report) of frames, minimum correlation, tracking error and volume change."""
    rows, curves = [], {}
    for name, stage, summary in zip(names, stages, summaries, strict=True):
        times, unit = time_axis(stage)
        r = read_stage(outdir / name / "correlation.h5", "correlation")[f"correlation/{feature}"]
        curves[name] = (times, r)
        volume = stage.data.get("mask_volume")
        error = stage.data.get("track_error")
        rows.append({"subject": name, "frames": summary["frames"],
                     "min_correlation": summary["min_correlation"],
                     "min_correlation_frame": summary["min_correlation_frame"],
                     "contour_error_mean_mm": float(np.mean(error[1:])) if error is not None
                     and len(error) > 1 else None,
                     "volume_change_percent": float(100 * np.ptp(volume) / volume[0])
                     if volume is not None else None})
    units = {time_axis(s)[1] for s in stages}
    label = "time (s)" if units == {"s"} else "frame"
    figure = plots.subjects_plot(outdir / "subjects.png", curves, label, feature)
    with atomic_path(outdir / "subjects.csv") as tmp, open(tmp, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows({k: "" if v is None else f"{v:.6g}" if isinstance(v, float) else v
                          for k, v in row.items()} for row in rows)
    write_subjects_report(outdir / "report.html", rows, figure, feature)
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
                    vertex_ids=(), points=(), truth: Path | None = None,
                    self_check: list[dict] | None = None) -> dict:
    """Correlate one features file, or several (one subfolder each and a comparison), into
    ``outdir``. Every input is checked before anything is written, and the folder is
    written whole: a temporary folder beside it, renamed onto it when complete.
    ``self_check``: the scores of `run --self-check` (one file; one dict a motion), shown in
    the report."""
    stages = [read_features(p, feature, reference, vertex_ids, points) for p in paths]
    if truth is not None and len(paths) > 1:
        raise BadInput("--truth: one features file at a time (the truth is one sequence's)")
    truth_error = truth_scores = None
    if truth is not None:
        _, data, scored = against_truth(stages[0], truth)
        truth_error = data["vertex_error_mean"]
        if "strain_error" in data and len(truth_error) > 1:
            truth_scores = {k: scored[k] for k in TRUTH_SCORES}
    _check_outdir(outdir, [*paths, *([truth] if truth else [])])
    with atomic_folder(outdir) as folder:
        if len(paths) == 1:
            summary = correlate_subject(stages[0], folder, feature, reference, ring,
                                        vertex_ids, points, truth_error, truth_scores,
                                        self_check)
            return {**summary, "output": str(outdir)}
        names = subject_names(paths)
        summaries = []
        for name, stage in zip(names, stages, strict=True):
            (folder / name).mkdir()
            summaries.append(correlate_subject(stage, folder / name, feature, reference, ring,
                                               vertex_ids, points))
        compare_subjects(stages, summaries, names, feature, folder)
    return {"output": str(outdir), "subjects": names,
            "min_correlation": {n: s["min_correlation"] for n, s in zip(names, summaries,
                                                                         strict=True)}}
