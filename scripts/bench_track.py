"""Tracking timing and ground-truth error on the phantom, at the paper's mesh size (~342
vertices), optionally side by side with Deformetrica 4.3 on the same frames.

    python scripts/bench_track.py [--frames 11] [--threads 2] [--config FILE]
                                  [--deformetrica /tmp/dfca/bin/python] [--subsample 0]
Prints seconds per frame (the mean over the tracked frames after the first, whose one-off
warm-up of ~1 s a long run amortises; the mean with it beside it), the time of a 400-frame
subject on one process (first frame + 399 of the others; `track` runs a long sequence's
segments in --threads worker processes, faster: docs/choices.md, Threads), the mean/max vertex
error against the phantom's truth (frames 0..10 reach the peak of the breathing cycle) and
the inverted quads.
`--config configs/fast.toml` times the fast preset (a coarser attachment, fewer iterations).

Deformetrica (not a dependency; the authors' settings: Registration, PointCloud attachment,
kernel width 8, 15 time points, GradientAscent, frame to frame on the boundary voxel centres;
see ../shared/peers/deformetrica.md). Set it up in its own virtual environment:
    python3 -m venv /tmp/dfca
    /tmp/dfca/bin/pip install torch==2.13.0
    /tmp/dfca/bin/pip install --no-deps deformetrica==4.3.0
    /tmp/dfca/bin/pip install numpy scipy scikit-learn nibabel matplotlib pillow psutil vtk \
        pykeops PyQt5 'setuptools<81'
then pass --deformetrica /tmp/dfca/bin/python; it runs scripts/deformetrica_pairs.py there.
"""

import argparse
import os
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from bladder4d import config, phantom, pipeline
from bladder4d.geometry import TriangleSurface
from bladder4d.io import open_sequence
from bladder4d.io.stagefile import read_stage
from bladder4d.mesh import mask_surface
from bladder4d.mesh.surface import boundary_voxel_centres


def truth_error(tracked: np.ndarray, truth_path: Path) -> np.ndarray:
    """(T, N) distances (mm) of tracked vertices (T, N, 3) from the phantom's true motion."""
    motion = phantom.Motion.from_arrays(read_stage(truth_path, "phantom_truth").data)
    true = np.stack([motion.forward(tracked[0], t) for t in range(len(tracked))])
    return np.linalg.norm(tracked - true, axis=-1)


def contour_error(tracked: np.ndarray, seq_path: Path) -> np.ndarray:
    """(T,) mean distance (mm) of tracked vertices to each frame's marching-cubes surface
    (the error track.h5 reports, the paper's metric)."""
    seq = open_sequence(seq_path)
    return np.array([TriangleSurface(*mask_surface(seq.frame(t), seq.affine, 0.0))
                     .distance(points).mean() for t, points in enumerate(tracked)])


def run_deformetrica(python: str, seq_path: Path, source: np.ndarray, tmp: Path,
                     subsample: int, threads: int, kernel_width: float = 8.0,
                     time_points: int = 15) -> tuple[np.ndarray, np.ndarray]:
    """Deformetrica frame to frame with the authors' settings (kernel width 8 mm for both the
    deformation and the PointCloud attachment, 15 time points), whatever our config says."""
    seq = open_sequence(seq_path)
    rng = np.random.default_rng(0)
    arrays = {"source": source, "kernel_width": kernel_width, "time_points": time_points,
              "max_iterations": 100}
    for t in range(1, seq.n_frames):
        pts = boundary_voxel_centres(seq.frame(t), seq.affine)
        if subsample and len(pts) > subsample:
            pts = pts[rng.choice(len(pts), subsample, replace=False)]
        arrays[f"target_{t}"] = pts
    np.savez(tmp / "dfca_in.npz", **arrays)
    script = Path(__file__).with_name("deformetrica_pairs.py")
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    subprocess.run([python, str(script), str(tmp / "dfca_in.npz"), str(tmp / "dfca_out.npz")],
                   check=True, env=env)
    out = np.load(tmp / "dfca_out.npz")
    return out["tracked"], out["seconds"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=11)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--config", default=None)
    ap.add_argument("--deformetrica", default=None, help="python of Deformetrica's venv")
    ap.add_argument("--deformetrica-kernel-width", type=float, default=8.0,
                    help="Deformetrica's kernel width, mm (the authors': 8)")
    ap.add_argument("--subsample", type=int, default=0,
                    help="Deformetrica target points per frame (0 = all; the paper: 210)")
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
        ours = read_stage(tmp / "track.h5", "track")
        err = truth_error(ours["trajectories"], tmp / "truth.h5")
        seconds = ours["diagnostics/seconds"][1:]
        per_frame = float(np.mean(seconds[1:]))
        subject = (seconds[0] + 399 * per_frame) / 60
        print(f"ours          vertices={summary['vertices']}  frames={summary['frames']}  "
              f"time_points={cfg['track']['time_points']}  seconds/frame={per_frame:.2f} "
              f"(with the first frame {np.mean(seconds):.2f})  400 frames on one process ~ "
              f"{subject:.1f} min  total={total:.1f}s  inverted quads="
              f"{int(ours['diagnostics/inverted_quads'].sum())}")
        print(f"ours          truth error mean={err.mean():.3f} mm  worst-frame mean="
              f"{err.mean(1).max():.3f} mm  max={err.max():.3f} mm  contour error last="
              f"{summary['error_last_mm']:.3f} mm")
        print("ours          per-frame mean error (mm):", np.round(err.mean(1), 3).tolist())
        if args.deformetrica:
            tracked, seconds = run_deformetrica(args.deformetrica, tmp / "seq.nii.gz",
                                                ours["trajectories"][0], tmp, args.subsample,
                                                args.threads, args.deformetrica_kernel_width)
            derr = truth_error(tracked, tmp / "truth.h5")
            dper = float(np.mean(seconds[1:]))  # every registration (each starts afresh)
            dcontour = contour_error(tracked, tmp / "seq.nii.gz")
            print(f"deformetrica  seconds/frame={dper:.2f} (median {np.median(seconds[1:]):.2f}, "
                  f"range {np.min(seconds[1:]):.1f}-{np.max(seconds[1:]):.1f})"
                  f"  truth error mean={derr.mean():.3f}"
                  f" mm  worst-frame mean={derr.mean(1).max():.3f} mm  max={derr.max():.3f} mm"
                  f"  contour error last={dcontour[-1]:.3f} mm")
            print("deformetrica  per-frame mean error (mm):",
                  np.round(derr.mean(1), 3).tolist())
            print(f"ratio         deformetrica/ours time = {dper / per_frame:.1f}x; worst-frame "
                  f"error ours {err.mean(1).max():.3f} vs {derr.mean(1).max():.3f} mm")


if __name__ == "__main__":
    main()
