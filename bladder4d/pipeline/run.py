"""The whole pipeline into one folder, skipping stages that are up to date."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from bladder4d.errors import BadInput, RunFailed
from bladder4d.io import open_sequence, read_stage
from bladder4d.io.atomic import (
    writable_target,
)
from bladder4d.io.nifti import frame_range
from bladder4d.io.stagefile import sha256
from bladder4d.mesh.surface import has_thick_slices
from bladder4d.phantom import MOTIONS, THICK_SLICES
from bladder4d.pipeline.common import check_outputs
from bladder4d.pipeline.correlate import correlate_stage
from bladder4d.pipeline.feature import check_feature_of_mesh_frame, feature_stage
from bladder4d.pipeline.mesh import mesh_frame, mesh_stage
from bladder4d.pipeline.phantom import make_phantom
from bladder4d.pipeline.score import TRUTH_SCORES, read_truth, score_stage
from bladder4d.pipeline.track import track_stage

log = logging.getLogger("bladder4d")

# `run --self-check`: the benchmark's protocol (scripts/bench_track_real.py), the motion's
# peak the last of five frames; on thick slices the frames half a voxel off the input's, as
# a scan's frames fall anywhere on the organ (at the input's own voxels frame 0 gives the
# mask back, where tracking scores a median 10-22 % better: docs/accuracy.md)
SELF_CHECK_FRAMES, SELF_CHECK_PERIOD, SELF_CHECK_OFFSET = 5, 8, 0.5
SELF_CHECK_SCORES = ("vertex_error_worst_frame_mean_mm", "vertex_error_max_mm",
                     "vertex_error_across_mm", "vertex_error_along_mm",
                     "affine_start_worst_frame_mean_mm", "registered_worst_frame_mean_mm",
                     "strain_error_relative")


def self_check(source: Path, outdir: Path, config: dict, label: int | None, motion: str,
               force: bool, progress: bool = True, frame: int = 0) -> dict:
    """How well tracking works on this anatomy and grid, into ``outdir/self_check/motion``:
    ``frame`` of ``source`` moved by the known ``motion`` preset over
    :data:`SELF_CHECK_FRAMES` frames on the source's own grid (`phantom --from`; on thick
    slices, unless ``[phantom] grid_offset`` says otherwise, moved by
    :data:`SELF_CHECK_OFFSET` of a voxel, where a scan's frames fall), then the whole
    pipeline on it with the same ``config`` and that truth (`run --truth`). Returns the
    scores of `score` (:data:`SELF_CHECK_SCORES`, mm) with ``motion``, ``frame``, ``frames``
    and ``grid_offset``; or ``motion`` and ``error`` where it could not be made (an organ too
    small for the motion), which a warning names: the run's own results do not depend on
    it."""
    folder = outdir / "self_check" / motion
    sequence, truth = folder / "seq.nii.gz", folder / "seq_truth.h5"
    # the header alone: `run_all` and `make_phantom` each read the file through
    spacing = open_sequence(source, label=label, threshold=config["input"]["threshold"],
                            verify=False).spacing
    thick = has_thick_slices(spacing, THICK_SLICES)
    offset = config["phantom"]["grid_offset"] or (SELF_CHECK_OFFSET if thick else 0.0)
    short = {**config, "phantom": {**config["phantom"], "frames": SELF_CHECK_FRAMES,
                                   "period": SELF_CHECK_PERIOD, "grid_offset": offset}}
    folder.mkdir(parents=True, exist_ok=True)
    log.info("--self-check %s: frame %d moved by the known motion, tracked into %s", motion,
             frame, folder)
    try:
        # the same seed, the same bytes: the stages below are skipped when up to date
        make_phantom(sequence, truth, short, source=source, motion=motion, label=label,
                     frame=frame)
        run_all(sequence, folder, config, None, force, progress, truth)
        scores = score_stage(folder / "track.h5", truth, None)
    except (BadInput, RunFailed) as exc:
        log.warning("--self-check %s: %s", motion, exc)
        return {"motion": motion, "error": str(exc)}
    return {"motion": motion, "frame": frame, "frames": SELF_CHECK_FRAMES, "grid_offset": offset,
            **{k: scores[k] for k in SELF_CHECK_SCORES if k in scores}}


def run_all(source: Path, outdir: Path, config: dict, label: int | None, force: bool,
            progress: bool = True, truth: Path | None = None, *,
            frames_text: str | None = None,
            check_motions: Sequence[str] = ()) -> dict:
    """mesh -> track -> feature -> correlate into ``outdir``; a stage whose output exists and
    was made from the same inputs, parameters and frames is skipped (``force`` redoes it).
    ``frames_text``: the frames tracked (:func:`bladder4d.io.nifti.frame_range`; None: all),
    the first of them meshed. With a phantom's ``truth`` file, the report adds the vertex
    error against the known motion; with ``check_motions`` (presets of
    :data:`bladder4d.phantom.MOTIONS`), the :func:`self_check` of each, in that order."""
    from bladder4d.io.stagefile import same_inputs

    mesh_h5, track_h5, feat_h5 = outdir / "mesh.h5", outdir / "track.h5", outdir / "features.h5"
    check_outputs([mesh_h5, track_h5, feat_h5], [source])
    seq = open_sequence(source, label=label, threshold=config["input"]["threshold"])
    frames = frame_range(frames_text, seq.n_frames)  # checked before mkdir
    if len(frames) < 2:  # before the mesh stage's work
        raise BadInput(f"{source}: {len(frames)} frame(s) selected; `run` tracks a sequence of "
                       "at least 2 (one frame's mesh: `bladder4d mesh`)")
    unknown = [m for m in check_motions if m not in MOTIONS]
    if unknown:
        raise BadInput(f"--self-check {unknown[0]}: choose from {', '.join(MOTIONS)}")
    if truth is not None:  # before minutes of work
        read_truth(truth, source, sha256(source), f"the input is {source}",
                   threshold=config["input"]["threshold"])
    writable_target(outdir, kind="folder")
    try:
        outdir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BadInput(f"{outdir}: cannot create the output folder ({exc.strerror})") from None
    done: dict[str, str] = {}

    def fresh(path, stage, sources, of_frames=lambda: True):
        ok = not force and same_inputs(path, stage, config, sources) and of_frames()
        done[stage] = "skipped (up to date)" if ok else "computed"
        return ok

    def tracked_frames() -> list[int]:  # those tracked and those left out (empty)
        tr = read_stage(track_h5, "track")
        skipped = tr["skipped_frames"] if "skipped_frames" in tr.data else []
        return sorted([*map(int, tr["frames"]), *map(int, skipped)])

    # an output of other frames is not current: the mesh lies on the first frame tracked
    if not fresh(mesh_h5, "mesh", [source], lambda: mesh_frame(mesh_h5) == frames[0]):
        mesh_stage(source, mesh_h5, config, frames[0], label, None)
    features_fresh = track_h5.exists() and fresh(feat_h5, "features", [source, track_h5])
    if not features_fresh:  # before the track's minutes: a mask the feature cannot take
        check_feature_of_mesh_frame(seq, config, mesh_h5)
    if not fresh(track_h5, "track", [source, mesh_h5],
                 lambda: tracked_frames() == list(frames)):
        # a run killed mid-track continues its checkpoint when it is of these inputs
        track_stage(source, track_h5, config, mesh_h5, frames_text, label, True, progress,
                    strict_resume=False)
    if not features_fresh or done["track"] == "computed":
        done["features"] = "computed"
        feature_stage(source, feat_h5, config, track_h5, None, None, None, label, "cpu", progress,
                      resume=True, strict_resume=False)  # and its checkpoint, as the track's
    # of the frame meshed, the first tracked
    checked = [self_check(source, outdir, config, label, motion, force, progress,
                          frame=frames[0]) for motion in dict.fromkeys(check_motions)]
    summary = correlate_stage([feat_h5], outdir / "correlate", "geodesic",
                              config["correlate"]["reference"], config["correlate"]["ring"],
                              truth=truth, self_check=checked or None)
    done["correlation"] = "computed"
    tr = read_stage(track_h5, "track")
    scored = {k: summary[k] for k in ("vertex_error_worst_frame_mean_mm", *TRUTH_SCORES)
              if k in summary}
    return {"output": str(outdir), "stages": done, "frames": int(len(tr["frames"])),
            "tracking_error_mean_mm": float(np.mean(tr["error"][1:])),
            "min_correlation": summary["min_correlation"], **scored,
            **({"self_check": checked} if checked else {}),
            "report": str(outdir / "correlate" / "report.html")}
