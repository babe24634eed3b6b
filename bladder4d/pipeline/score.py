"""The score stage: a track against a phantom's known motion."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from bladder4d import phantom as phantom_mod
from bladder4d.errors import BadInput
from bladder4d.io import read_stage, write_stage
from bladder4d.pipeline.common import check_outputs


def read_truth(truth_path: Path, sequence_sha256: str | None, made_from: str):
    """The phantom truth file ``truth_path``, refused when it is the truth of another sequence
    than the one whose SHA-256 is ``sequence_sha256`` (None: not checked); ``made_from``
    says which sequence in the message."""
    truth = read_stage(truth_path, "phantom_truth")
    if sequence_sha256 is not None and sequence_sha256 not in json.loads(
            truth.attrs.get("source_sha256", "[]")):
        raise BadInput(f"{truth_path}: the truth of another sequence ({made_from}, whose "
                       "content differs)")
    return truth


def vertex_errors(stage, truth_path: Path, positions: np.ndarray,
                  frames: np.ndarray) -> np.ndarray:
    """(T, N) mm: distance of tracked ``positions`` (T, N, 3) at ``frames`` from where the
    known motion of the phantom truth file ``truth_path`` puts frame ``frames[0]``'s
    points. ``stage`` (a track or features file) must come from that truth's sequence."""
    tracked = json.loads(stage.attrs.get("source_sha256", "[]"))[:1]
    truth = read_truth(truth_path, tracked[0] if tracked else None,
                       f"{stage.path} was made from {json.loads(stage.attrs['source'])[0]}"
                       if tracked else "")
    motion = phantom_mod.Motion.from_arrays(truth.data)
    frames = np.asarray(frames).astype(int)
    if frames.max() >= motion.n_frames:
        raise BadInput(f"{truth_path}: has {motion.n_frames} frames, {stage.path} reaches "
                       f"frame {frames.max()}: not this sequence's truth")
    reference = (motion.inverse(positions[0], int(frames[0])) if frames[0]
                 else positions[0])
    true = np.stack([motion.forward(reference, int(t)) for t in frames])
    return np.linalg.norm(positions - true, axis=-1)


def score_stage(track_path: Path, truth_path: Path, output: Path | None) -> dict:
    """Per-frame vertex error (mm) of a track against a phantom's truth -> score.h5."""
    check_outputs([output], [track_path, truth_path])
    tr = read_stage(track_path, "track")
    frames = tr["frames"].astype(int)
    err = vertex_errors(tr, truth_path, tr["trajectories"], frames)
    data = {"frames": frames, "vertex_error_mean": err.mean(1), "vertex_error_max": err.max(1)}
    if output is not None:
        write_stage(output, "score", data, sources=[track_path, truth_path])
    return {"output": str(output) if output else None,
            "vertex_error_mean_mm": float(err.mean()), "vertex_error_worst_frame_mean_mm":
            float(err.mean(1).max()), "vertex_error_max_mm": float(err.max()),
            "per_frame_mean_mm": [round(float(x), 4) for x in err.mean(1)]}
