"""The ``bladder4d`` command line: a thin click layer over the stage drivers
(:mod:`bladder4d.pipeline`); the shared options and error handling are in
:mod:`bladder4d.cli_options`."""

from __future__ import annotations

from pathlib import Path

import click

from bladder4d import __version__, pipeline
from bladder4d import config as config_mod
from bladder4d import phantom as phantom_mod
from bladder4d.cli_options import common, default_output

existing = click.Path(exists=False, dir_okay=True, path_type=Path)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="bladder4d")
def main() -> None:
    """Track a soft organ through a 4D segmentation and characterise how it deforms.

    Stages: mesh -> track -> feature -> correlate (or all at once: run). Method of Makki et al.,
    "A new geodesic-based feature for characterization of 3D shapes", ICPR 2020.
    """


@main.command()
@click.argument("destination", metavar="OUTPUT", type=click.Path(path_type=Path))
@click.option("--truth", type=click.Path(path_type=Path), default=None,
              help="Ground-truth motion file (default: OUTPUT stem + _truth.h5).")
@click.option("--frames", type=click.IntRange(1), default=None, help="Number of frames.")
@click.option("--period", type=click.IntRange(2), default=None, help="Frames per breathing cycle.")
@click.option("--shape", type=(int, int, int), default=None, help="Grid size X Y Z (voxels).")
@click.option("--voxel-size", type=(float, float, float), default=None, help="Voxel size in mm.")
@click.option("--noise", type=click.FloatRange(0, 1), default=None,
              help="Probability of flipping a voxel near the boundary.")
@click.option("--jitter", type=click.FloatRange(0), default=None,
              help="Segmentation noise: rms mm of a smooth random offset of each frame's "
                   "boundary (correlation length: phantom.jitter_length).")
@click.option("--seed", type=int, default=None,
              help="Random seed of the noise and of --motion random and bumps.")
@click.option("--from", "source", type=click.Path(path_type=Path), default=None,
              help="Move this organ mask (its --source-frame; --label of a label map) "
                   "instead.")
@click.option("--source-frame", type=click.IntRange(0), default=0, show_default=True,
              help="The frame of --from's sequence to move.")
@click.option("--motion", type=click.Choice(list(phantom_mod.MOTIONS)), default=None,
              help="Known motion preset (README) of --from's organ (default breathing), or "
                   "of the built-in organ at rest (default: its own [phantom] motion).")
@click.option("--label", type=int, default=None, help="Organ label of --from's label map.")
@click.option("--grid-offset", type=click.FloatRange(0, 1, max_open=True), default=None,
              help="--from or --motion: the frames' voxels moved by this fraction of a voxel "
                   "along each axis (default 0: the mask's own voxels). On thick slices, "
                   "where the slices fall on the organ changes how well its motion can be "
                   "tracked.")
@common
def phantom(destination, truth, frames, period, shape, voxel_size, noise, jitter, seed, source,
            source_frame, motion, label, grid_offset, config_path, output, **_):
    """Write a 4D mask sequence with known motion (OUTPUT.nii.gz) and its truth file.

    By default a synthetic bladder-like organ; with --from, your own organ mask moved by a
    known motion, so that `run` and `score` show how well tracking works on your anatomy
    (--motion alone moves the synthetic organ by that preset instead).
    """
    cfg = config_mod.load(config_path, {"phantom": {
        "frames": frames, "period": period, "shape": list(shape) if shape else None,
        "voxel_size": list(voxel_size) if voxel_size else None, "noise": noise,
        "jitter": jitter, "seed": seed, "grid_offset": grid_offset}})
    target = Path(output) if output else destination
    if not str(target).endswith((".nii", ".nii.gz")):
        raise click.BadParameter("must end in .nii or .nii.gz", param_hint="OUTPUT")
    truth = truth or default_output(target, "_truth.h5")
    if source_frame and source is None:
        raise click.UsageError("--source-frame is a frame of --from MASK")
    return pipeline.make_phantom(target, truth, cfg, source, motion, label, source_frame)


@main.command()
@click.argument("source", type=existing)
@click.option("--frame", type=click.IntRange(0), default=0, help="Frame of the sequence to mesh.")
@click.option("--label", type=int, default=None, help="Organ label of a label map.")
@click.option("--vertices", type=int, default=None, help="Target vertex count (±20 %).")
@click.option("--edge-length", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Target edge length in mm (instead of --vertices).")
@click.option("--export", type=click.Path(path_type=Path), default=None,
              help="Also write .vtk/.vtu/.obj/.ply for ParaView or 3D Slicer.")
@common
def mesh(source, frame, label, vertices, edge_length, export, output, config_path, **_):
    """Regular pure-quad mesh of the organ surface (mask frame or mesh file) -> mesh.h5."""
    if vertices is not None and edge_length is not None:
        raise click.UsageError("give --vertices or --edge-length, not both")
    cfg = config_mod.load(config_path, {"mesh": {"vertices": vertices, "edge_length": edge_length}})
    output = Path(output) if output else default_output(source, "_mesh.h5")
    return pipeline.mesh_stage(Path(source), output, cfg, frame, label, export)




@main.command()
@click.argument("source", type=existing)
@click.option("-m", "--mesh", "mesh_path", type=click.Path(path_type=Path), default=None,
              help="mesh.h5 of frame 0 (default: built from the first frame).")
@click.option("--frames", "frames_text", default=None,
              help="Frames K, A:B or A:B:S (B exclusive, S the step).")
@click.option("--label", type=int, default=None, help="Organ label of a label map.")
@click.option("--resume", is_flag=True, help="Continue an interrupted run from its checkpoint.")
@click.option("--mode", type=click.Choice(["anchored", "sequential"]), default=None)
@click.option("--attachment", type=click.Choice(["varifold", "pointcloud", "chamfer"]),
              default=None)
@click.option("--device", type=click.Choice(["cpu", "cuda"]), default="cpu",
              help="Torch device (the CUDA path is the same code).")
@common
def track(source, mesh_path, frames_text, label, resume, mode, attachment, device, output,
          config_path, progress, **_):
    """Track the frame-0 mesh vertices through the sequence (LDDMM) -> track.h5."""
    if device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise click.UsageError("--device cuda: no CUDA device available")
    cfg = config_mod.load(config_path, {"track": {"mode": mode, "attachment": attachment}})
    output = Path(output) if output else default_output(source, "_track.h5")
    return pipeline.track_stage(Path(source), output, cfg, mesh_path, frames_text, label,
                                resume, progress, device)


@main.command()
@click.argument("track_path", metavar="TRACK", type=click.Path(path_type=Path))
@click.argument("truth_path", metavar="TRUTH", type=click.Path(path_type=Path))
@click.option("--features", "with_features", is_flag=True,
              help="Also the features: computed again at the true vertices (as long as the "
                   "feature stage), to show what the tracking error does to f and to the "
                   "correlation with frame 0. TRACK is then a features.h5 or a `run` folder.")
@common
def score(track_path, truth_path, with_features, output, progress, **_):
    """Per-frame vertex error (mm) of a track.h5, features.h5 or `run` folder against a
    phantom's truth.h5, and what it does to the strain and the area ratio."""
    from bladder4d.pipeline.score import scored_file

    output = (Path(output) if output
              else default_output(scored_file(track_path, with_features), "_score.h5"))
    return pipeline.score_stage(track_path, truth_path, output, features=with_features,
                                progress=progress)




@main.command()
@click.argument("source", type=existing)
@click.option("-t", "--track", "track_path", type=click.Path(path_type=Path), default=None,
              help="track.h5: features at every tracked frame.")
@click.option("-m", "--mesh", "mesh_path", type=click.Path(path_type=Path), default=None,
              help="mesh.h5: features of one shape at its vertices.")
@click.option("--points", "points_path", type=click.Path(path_type=Path), default=None,
              help="Text/CSV file of x y z world points (mm) instead of a mesh.")
@click.option("--frames", "frames_text", default=None, help="Frames K, A:B or A:B:S of the track.")
@click.option("--label", type=int, default=None, help="Organ label of a label map.")
@click.option("--resume", is_flag=True, help="Continue an interrupted run from its checkpoint.")
@click.option("--device", type=click.Choice(["cpu", "cuda"]), default="cpu")
@common
def feature(source, track_path, mesh_path, points_path, frames_text, label, resume, device,
            output, config_path, progress, **_):
    """Geodesic feature f = R/G, thickness, covariance features and strain -> features.h5."""
    if sum(p is not None for p in (track_path, mesh_path, points_path)) != 1:
        raise click.UsageError("give exactly one of -t/--track, -m/--mesh, --points")
    if device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise click.UsageError("--device cuda: no CUDA device available")
    cfg = config_mod.load(config_path)
    output = Path(output) if output else default_output(source, "_features.h5")
    return pipeline.feature_stage(Path(source), output, cfg, track_path, mesh_path, points_path,
                                  frames_text, label, device, progress, resume=resume)




def _point(text: str) -> tuple[float, float, float]:
    try:
        x, y, z = (float(v) for v in text.split(","))
    except ValueError:
        raise click.BadParameter(f"{text!r} is not X,Y,Z", param_hint="--point") from None
    return x, y, z


@main.command()
@click.argument("features", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--feature", default="geodesic", help="Feature of the regional curves and maps.")
@click.option("--reference", type=click.IntRange(0), default=None,
              help="Reference frame: its place among the tracked frames (0: the first).")
@click.option("--vertex", "vertex_ids", type=int, multiple=True, help="Vertex id (repeatable).")
@click.option("--point", "points", multiple=True, help="World point X,Y,Z mm -> nearest vertex.")
@click.option("--truth", type=click.Path(path_type=Path), default=None,
              help="Phantom truth file: the report adds the vertex error against it.")
@common
def correlate(features, feature, reference, vertex_ids, points, truth, output, config_path,
              **_):
    """Correlation curves, regional evolution, plots, VTU series and report -> OUTDIR."""
    from bladder4d.pipeline import correlate_stage

    cfg = config_mod.load(config_path, {"correlate": {"reference": reference}})
    outdir = Path(output) if output else default_output(features[0], "_correlate")
    return correlate_stage(list(features), outdir, feature, cfg["correlate"]["reference"],
                           cfg["correlate"]["ring"], vertex_ids, tuple(_point(p) for p in points),
                           truth)


def _presets(ctx, param, values: tuple[str, ...]) -> tuple[str, ...]:
    """The motion presets of a repeatable, comma-separated option, each checked, in order,
    each once."""
    presets = [p.strip() for value in values for p in value.split(",") if p.strip()]
    if values and not presets:  # `--self-check ""`: asked for, but none named
        raise click.BadParameter(f"name a motion preset: choose from "
                                 f"{', '.join(phantom_mod.MOTIONS)}")
    for preset in presets:
        if preset not in phantom_mod.MOTIONS:
            raise click.BadParameter(f"{preset!r} is not a motion preset: choose from "
                                     f"{', '.join(phantom_mod.MOTIONS)}")
    return tuple(dict.fromkeys(presets))


@main.command()
@click.argument("source", type=existing, required=False)
@click.option("--label", type=int, default=None, help="Organ label of a label map.")
@click.option("--frames", "frames_text", default=None,
              help="Frames K, A:B or A:B:S (B exclusive, S the step); the first is meshed "
                   "(default: every frame).")
@click.option("--force", is_flag=True, help="Redo every stage even when its output is current.")
@click.option("--manifest", type=click.Path(path_type=Path), default=None,
              help="Batch manifest: run one of its rows into OUTDIR/SUBJECT (job arrays).")
@click.option("--index", type=click.IntRange(0), default=None, envvar="SLURM_ARRAY_TASK_ID",
              help="0-based row of --manifest (default: $SLURM_ARRAY_TASK_ID).")
@click.option("--truth", type=click.Path(path_type=Path), default=None,
              help="Phantom truth file of SOURCE: the report adds the vertex error.")
@click.option("--self-check", "check_motions", multiple=True, callback=_presets,
              metavar="PRESET[,PRESET...]",
              help="Also track frame 0 moved by each of these known motions (5 frames, as "
                   "`phantom --from`) into OUTDIR/self_check/PRESET; the report gives their "
                   "vertex errors: how well tracking works on this anatomy and grid. "
                   "Repeatable.")
@common
def run(source, label, frames_text, force, manifest, index, truth, check_motions, output,
        config_path, progress, **_):
    """The whole pipeline (mesh, track, feature, correlate) with the defaults -> OUTDIR.

    With --manifest and --index, runs that subject of a batch manifest (its own label and
    config) into OUTDIR/SUBJECT, the same layout as `bladder4d batch`.
    """
    if manifest is not None:
        from bladder4d.workflow import read_manifest

        if source is not None:
            raise click.UsageError("give SOURCE or --manifest, not both")
        if index is None:
            raise click.UsageError("--manifest needs --index (or $SLURM_ARRAY_TASK_ID)")
        if output is None:
            raise click.UsageError("--manifest needs -o OUTDIR")
        subjects = read_manifest(manifest, config_path)
        if index >= len(subjects):
            raise click.BadParameter(f"{index}: the manifest has {len(subjects)} subjects "
                                     f"(0..{len(subjects) - 1})", param_hint="--index")
        subject = subjects[index]
        cfg = config_mod.load(subject.config)
        return pipeline.run_all(subject.sequence, Path(output) / subject.name, cfg,
                                subject.label if label is None else label, force, progress,
                                frames_text=frames_text, check_motions=check_motions)
    if source is None:
        raise click.UsageError("missing SOURCE (or --manifest with --index)")
    cfg = config_mod.load(config_path)
    outdir = Path(output) if output else default_output(source, "_bladder4d")
    return pipeline.run_all(Path(source), outdir, cfg, label, force, progress, truth,
                            frames_text=frames_text, check_motions=check_motions)


@main.command()
@click.argument("manifest", type=click.Path(path_type=Path))
@click.option("--cores", type=click.IntRange(1), default=None,
              help="Cores of a local run (default: all).")
@click.option("--jobs", type=click.IntRange(1), default=None,
              help="Jobs at once (cluster execution).")
@click.option("--profile", type=click.Path(path_type=Path), default=None,
              help="Snakemake profile folder (cluster settings).")
@click.option("--executor", default=None,
              help="Snakemake executor, e.g. slurm (needs snakemake-executor-plugin-slurm).")
@click.option("--dry-run", is_flag=True, help="List the jobs that would run; run nothing.")
@common
def batch(manifest, cores, jobs, profile, executor, dry_run, output, config_path, progress,
          **_):
    """Run many subjects on Snakemake (local, SLURM, profiles) -> OUTDIR/SUBJECT, summary.csv.

    MANIFEST is a TSV/CSV with a header: subject, sequence, optional label and config (paths
    relative to the manifest). --config is the default config of rows without their own and
    sets the per-rule threads and memory ([batch]). A rerun redoes only what is missing or
    out of date; a failing subject does not stop the others (exit 1 at the end).
    """
    from bladder4d.workflow.runner import run_batch

    if output is None:
        raise click.UsageError("batch needs -o OUTDIR")
    return run_batch(manifest, Path(output), Path(config_path) if config_path else None,
                     cores, jobs, profile, executor, dry_run, quiet=not progress)
