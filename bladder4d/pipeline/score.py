"""The score stage: a track against a phantom's known motion."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from bladder4d import phantom as phantom_mod
from bladder4d.errors import BadInput
from bladder4d.io import read_stage, write_stage
from bladder4d.pipeline.common import check_outputs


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
