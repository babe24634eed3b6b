"""The score stage: a track against a phantom's known motion."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from bladder4d import phantom as phantom_mod
from bladder4d.analysis.known_motion import (
    across_and_along,
    affine_start_positions,
    map_errors,
    relative,
    strain_errors,
)
from bladder4d.errors import BadInput
from bladder4d.io import open_sequence, read_stage, write_stage
from bladder4d.io.nifti import frame_files, frame_masks, mask_digest
from bladder4d.pipeline.common import check_outputs
from bladder4d.pipeline.feature import features_at


def read_truth(truth_path: Path, sequence: Path | None, sequence_sha256: str | None,
               made_from: str, *, threshold: float = 0.5):
    """The phantom truth file ``truth_path``, refused when it is the truth of another sequence
    than ``sequence`` (a path; its file's SHA-256 ``sequence_sha256``; None: not checked):
    the file must be the phantom's own, or hold the same masks on the same grid (the phantom
    converted to another format or data type, read at ``threshold``). ``made_from`` says
    which sequence in the message."""
    truth = read_stage(truth_path, "phantom_truth")
    if sequence_sha256 is None or sequence_sha256 in json.loads(
            truth.attrs.get("source_sha256", "[]")):
        return truth
    if not _same_masks(truth, sequence, threshold):
        raise BadInput(f"{truth_path}: the truth of another sequence ({made_from}, whose "
                       "masks differ)")
    return truth


def _same_masks(truth, sequence: Path | None, threshold: float) -> bool:
    """Whether ``sequence`` holds the masks, on the grid, that the phantom truth ``truth``
    was made with (its ``masks_sha256``; False where it has none or the file is gone)."""
    digest = truth.attrs.get("masks_sha256")
    if not digest or sequence is None or not (Path(sequence).exists() or frame_files(sequence)):
        return False
    try:
        seq = open_sequence(sequence, threshold=threshold)
        return (seq.affine.shape == truth["affine"].shape
                and np.allclose(seq.affine, truth["affine"], atol=1e-4)
                and mask_digest(frame_masks(seq)) == digest)
    except BadInput:  # not a mask sequence as bladder4d reads one: not this phantom
        return False


# what `run --truth` and `correlate --truth` report of `score`'s summary (a mesh's vertices)
TRUTH_SCORES = ("vertex_error_across_mm", "vertex_error_along_mm", "strain_error_relative",
                "strain_error_mean")


def true_positions(stage, truth_path: Path, positions: np.ndarray,
                   frames: np.ndarray) -> np.ndarray:
    """(T, N, 3) mm: where the known motion of the phantom truth file ``truth_path`` puts
    frame ``frames[0]``'s points ``positions[0]`` at each of ``frames``. ``stage`` (a track or
    features file) must come from that truth's sequence."""
    tracked = json.loads(stage.attrs.get("source_sha256", "[]"))[:1]
    source = Path(json.loads(stage.attrs["source"])[0]) if tracked else None
    threshold = json.loads(stage.attrs.get("config", "{}")).get("input", {}).get("threshold",
                                                                                 0.5)
    truth = read_truth(truth_path, source, tracked[0] if tracked else None,
                       f"{stage.path} was made from {source}" if tracked else "",
                       threshold=threshold)
    motion = phantom_mod.Motion.from_arrays(truth.data)
    frames = np.asarray(frames).astype(int)
    if frames.max() >= motion.n_frames:
        raise BadInput(f"{truth_path}: has {motion.n_frames} frames, {stage.path} reaches "
                       f"frame {frames.max()}: not this sequence's truth")
    reference = (motion.inverse(positions[0], int(frames[0])) if frames[0]
                 else positions[0])
    return np.stack([motion.forward(reference, int(t)) for t in frames])


def scored_file(path: Path, features: bool) -> Path:
    """The file that ``score`` reads for TRACK ``path``: the file itself, or in a `run` folder
    its track.h5 (its features.h5 where the ``features`` are scored too)."""
    if path.is_dir():
        return path / ("features.h5" if features else "track.h5")
    return path


def against_truth(stage, truth_path: Path) -> tuple[np.ndarray, dict, dict]:
    """A track or features file's vertices against the phantom truth file ``truth_path``:
    (the true positions (T, N, 3) mm, per-frame arrays for score.h5, the summary). Per frame
    the vertex error, for an anchored track also that of each frame's affine start alone
    (its (4, 4) world affine applied to the first frame's vertices), for a track smoothed
    over time that of each frame's registration before the smoothing, and for a mesh's
    vertices the error's parts across and along the surface (:func:`across_and_along`) and
    what it does to the strain and the area ratio (:func:`strain_errors`)."""
    positions = stage["trajectories" if stage.stage == "track" else "vertices"]
    frames = stage["frames"].astype(int)
    true = true_positions(stage, truth_path, positions, frames)
    err = np.linalg.norm(positions - true, axis=-1)
    per_frame = err.mean(1)
    worst = int(per_frame.argmax())
    data = {"frames": frames, "vertex_error_mean": per_frame, "vertex_error_max": err.max(1)}
    summary = {"vertex_error_mean_mm": float(err.mean()),
               "vertex_error_worst_frame_mean_mm": float(per_frame[worst]),
               "vertex_error_max_mm": float(err.max()),
               "per_frame_mean_mm": [round(float(x), 4) for x in per_frame]}
    if stage.stage == "track" and "affine_start" in stage.data and _anchored(stage):
        # what the affine start alone gives: where it is the lower, the frames show no change
        # of shape that the LDDMM step follows rightly (a rigid drift on thick slices)
        alone = affine_start_positions(stage["affine_start"], positions[0])
        per_frame_affine = np.linalg.norm(alone - true, axis=-1).mean(1)
        data["affine_start_error_mean"] = per_frame_affine
        summary["affine_start_worst_frame_mean_mm"] = float(per_frame_affine.max())
    if stage.stage == "track" and "trajectories_registered" in stage.data:
        # each frame's registration before the smoothing over time: what the smoothing did
        per_frame_registered = np.linalg.norm(stage["trajectories_registered"] - true,
                                              axis=-1).mean(1)
        data["registered_error_mean"] = per_frame_registered
        summary["registered_worst_frame_mean_mm"] = float(per_frame_registered.max())
    if "faces" in stage.data:  # a mesh's vertices (points of a --points file have no edges)
        data.update(across_and_along(stage["faces"], positions, true))
        data.update(strain_errors(stage["faces"], positions, true))
        summary.update({
            "vertex_error_across_mm": float(data["vertex_error_across"][worst]),
            "vertex_error_along_mm": float(data["vertex_error_along"][worst]),
            "strain_error_mean": float(data["strain_error"][1:].mean()) if len(frames) > 1
            else 0.0,
            "strain_error_relative": relative(data["strain_error"], data["strain_true"]),
            "area_ratio_error_relative": relative(data["area_ratio_error"],
                                                  data["area_change_true"])})
    return true, data, summary


def _anchored(stage) -> bool:
    """Whether a track file's frames were registered from its first frame (each frame's
    affine start then maps the first frame's vertices; in sequential mode the previous
    frame's)."""
    config = json.loads(stage.attrs.get("config", "{}"))
    return config.get("track", {}).get("mode", "anchored") == "anchored"


def score_stage(track_path: Path, truth_path: Path, output: Path | None, *,
                features: bool = False, workers: int | None = None,
                progress: bool = False) -> dict:
    """A track against a phantom's truth -> score.h5: per frame, the vertex error (mm), its
    parts across and along the surface and what it does to the strain and the area ratio
    (:func:`against_truth`); with ``features``,
    also to the features, computed again at the true vertices (as long as the feature stage
    takes; :func:`map_errors`). ``track_path``: a track or features file, or a `run` folder
    (its track.h5, or its features.h5 with ``features``)."""
    track_path = scored_file(track_path, features)
    check_outputs([output], [track_path, truth_path])
    made = read_stage(track_path, ("track", "features"))
    if features and made.stage != "features":
        raise BadInput(f"{track_path}: a track file; scoring the features takes the features "
                       "file made from it (or the `run` folder)")
    frames = made["frames"].astype(int)
    true, data, summary = against_truth(made, truth_path)
    if features:
        at_truth = features_at(made, true, workers=workers, progress=progress)
        maps = map_errors(made["geodesic"], at_truth["geodesic"])
        data.update({f"geodesic_{k}": v for k, v in maps.items()})
        # the frame that the truth shows as most deformed, as `correlate` reports it
        defined = np.isfinite(maps["correlation_true"])
        peak = int(np.nanargmin(maps["correlation_true"])) if defined.any() else 0
        summary.update({
            "geodesic_error_relative": float(np.nanmean(maps["error"][1:])) if len(frames) > 1
            else 0.0,
            "geodesic_error_per_change": relative(maps["error"], maps["change_true"]),
            "correlation_drop_tracked": float(1 - maps["correlation_tracked"][peak]),
            "correlation_drop_true": float(1 - maps["correlation_true"][peak]),
            "correlation_drop_frame": int(frames[peak])})
    if output is not None:
        write_stage(output, "score", data, sources=[track_path, truth_path])
    return {"output": str(output) if output else None, **summary}
