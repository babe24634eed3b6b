"""Tracking timing and ground-truth error on the phantom, at the paper's mesh size (~342 vertices).

    python scripts/bench_track.py [--frames 10] [--threads 2] [--config configs/paper.toml]
Prints per-frame seconds, the extrapolated time of a 400-frame subject, and the mean/max
vertex error against the phantom's truth.

Side by side with Deformetrica 4.3 (not a dependency; see ../shared/peers/deformetrica.md):
    python3 -m venv /tmp/dfca && . /tmp/dfca/bin/activate
    pip install torch==2.13.0 && pip install --no-deps deformetrica==4.3.0
    pip install numpy scipy scikit-learn nibabel matplotlib pillow psutil vtk pykeops PyQt5 \
        'setuptools<81'
The Deformetrica comparison is not run by this script yet (see the issue note).
"""

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from bladder4d import config, pipeline


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--config", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = config.load(args.config)
    cfg["phantom"]["frames"] = args.frames
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        pipeline.make_phantom(tmp / "seq.nii.gz", tmp / "truth.h5", cfg)
        start = time.perf_counter()
        summary = pipeline.track_stage(tmp / "seq.nii.gz", tmp / "track.h5", cfg, None, None,
                                       None, False, False)
        total = time.perf_counter() - start
        score = pipeline.score_stage(tmp / "track.h5", tmp / "truth.h5", None)
    per_frame = summary["seconds_per_frame"]
    print(f"track  vertices={summary['vertices']}  frames={summary['frames']}  "
          f"seconds/frame={per_frame:.2f}  400-frame subject ~ {400 * per_frame / 60:.1f} min  "
          f"total={total:.1f}s")
    print(f"truth  vertex error mean={score['vertex_error_mean_mm']:.3f} mm  worst-frame mean="
          f"{score['vertex_error_worst_frame_mean_mm']:.3f} mm  max="
          f"{score['vertex_error_max_mm']:.3f} mm  contour error last="
          f"{summary['error_last_mm']:.3f} mm")
    print("per-frame mean error (mm):", np.round(score["per_frame_mean_mm"], 3).tolist())


if __name__ == "__main__":
    main()
