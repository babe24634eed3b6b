"""Feature stage timing and memory: the geodesic feature of a ball and of an ellipsoid at a
stated working grid, converged, one frame alone and frame after frame of a breathing ellipsoid
(each frame warm-started from the previous one, as `bladder4d feature` does), beside a plain
conv3d Jacobi baseline (the authors' fixed-sweep style) at the same tolerance, and the peak
memory of one frame at a larger grid.

    python scripts/bench_feature.py [--grid 128] [--threads 2] [--baseline-seconds 60]
                                    [--memory-grid 256]
Prints seconds per frame (first call and the median of three repeated calls of the same frame;
for the sequence, the median over its frames after the first), CG iterations and residual; the
baseline's sweeps, time and residual (stopped after --baseline-seconds); and the peak resident
memory of a child process computing one frame at --memory-grid (torch and numpy imports
included).
"""

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time

import numpy as np
import torch

from bladder4d import config
from bladder4d.features.geodesic import geodesic_field
from bladder4d.features.laplace import solve_laplace


def ball_radius(grid: int, params: dict) -> float:
    """The radius a (voxels) whose sphere of R = 1.6 a, plus the margins, fills ``grid``."""
    return (grid / 2 - params["margin_voxels"] - 2) / 1.6


def organ(grid: int, params: dict, kind: str) -> np.ndarray:
    """A ball (or an ellipsoid of the same major axis) whose R = 1.6 a sphere box (+margins)
    is the requested working grid."""
    a = ball_radius(grid, params)
    n = int(2 * a + 8)
    g = np.indices((n, n, n)).astype(float) - (n - 1) / 2
    axes = np.array([a, a, a]) if kind == "ball" else np.array([a, 0.7 * a, 0.5 * a])
    return ((g / axes.reshape(3, 1, 1, 1)) ** 2).sum(0) <= 1


def breathing(grid: int, params: dict, frames: int = 9) -> list[np.ndarray]:
    """An ellipsoid (axes a, 0.7 a, 0.5 a as in :func:`organ`) whose axes change by up to
    4-5 % over a cycle of 10 frames."""
    a = ball_radius(grid, params)
    n = int(2 * a + 12)
    g = np.indices((n, n, n)).astype(np.float32) - (n - 1) / 2
    out = []
    for t in range(frames):
        s = np.sin(np.pi * t / 10) ** 2
        axes = np.array([a * (1 - 0.04 * s), 0.7 * a * (1 + 0.05 * s), 0.5 * a * (1 - 0.03 * s)])
        out.append(((g / axes.reshape(3, 1, 1, 1)) ** 2).sum(0) <= 1)
    return out


def timed_sequence(masks: list[np.ndarray], params: dict) -> tuple[float, list[int]]:
    """Median seconds per frame after the first, and every frame's CG iterations."""
    field, seconds, iterations = None, [], []
    for mask in masks:
        start = time.perf_counter()
        field = geodesic_field(mask, np.eye(4), **params, previous=field)
        seconds.append(time.perf_counter() - start)
        iterations.append(field.diagnostics["laplace_iterations"])
    return statistics.median(seconds[1:]), iterations


def timed(mask: np.ndarray, params: dict) -> tuple[float, float, dict]:
    start = time.perf_counter()
    field = geodesic_field(mask, np.eye(4), **params)
    first = time.perf_counter() - start
    warm = []
    for _ in range(3):
        start = time.perf_counter()
        field = geodesic_field(mask, np.eye(4), **params)
        warm.append(time.perf_counter() - start)
    return first, statistics.median(warm), field.diagnostics


def peak_memory(grid: int, threads: int) -> float:
    """Peak RSS (MB) of a fresh process computing one frame at ``grid``."""
    code = ("import resource, numpy as np, torch, sys; sys.path.insert(0, 'scripts');"
            f"torch.set_num_threads({threads});"
            "from bench_feature import organ; from bladder4d import config;"
            "from bladder4d.features.geodesic import geodesic_field;"
            "p = {**config.feature_options(config.defaults()), 'max_cells': 0};"
            f"f = geodesic_field(organ({grid}, p, 'ball'), np.eye(4), **p);"
            "print(f.diagnostics['grid'][0], resource.getrusage(resource.RUSAGE_SELF)"
            ".ru_maxrss / 1024)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    return int(out[0]), float(out[1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--grid", type=int, default=128, help="working grid size (voxels a side)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--baseline-seconds", type=float, default=60.0)
    ap.add_argument("--memory-grid", type=int, default=256)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    # the stated working grid, whatever its size (feature.max_cells would bound it)
    p = {**config.feature_options(config.defaults()), "max_cells": 0}
    results = {}
    for kind in ("ball", "ellipsoid"):
        first, warm, d = timed(organ(args.grid, p, kind), p)
        results[kind] = warm
        print(f"ours      {kind:9s} grid={d['grid']}  seconds/frame={warm:.2f} (first call "
              f"{first:.2f})  laplace={d['laplace_seconds']:.2f}s  cg_iterations="
              f"{d['laplace_iterations']}  residual={d['laplace_residual']:.1e}")
    per_frame, iterations = timed_sequence(breathing(args.grid, p), p)
    results["sequence"] = per_frame
    print(f"ours      sequence  {len(iterations)} frames of a breathing ellipsoid, warm-started: "
          f"seconds/frame={per_frame:.2f} (median after the first)  cg_iterations={iterations}")
    # baseline: plain Jacobi with conv3d from h = 0 in the shell, same boundaries (ball)
    shape = tuple(d["grid"])
    a = ball_radius(args.grid, p)
    c = (np.array(shape) - 1) / 2
    gg = np.indices(shape).astype(float)
    dist = np.sqrt(((gg - c.reshape(3, 1, 1, 1)) ** 2).sum(0))
    inner = dist <= a - 1
    fixed = inner | (dist >= 1.6 * a)
    fixed[[0, -1]] = fixed[:, [0, -1]] = fixed[:, :, [0, -1]] = True
    values = torch.as_tensor(np.where(inner, 0.0, p["outer_value"]), dtype=torch.float32)
    fixed_t = torch.as_tensor(fixed)
    start, sweeps, res = time.perf_counter(), 0, float("inf")
    h = torch.zeros_like(values)
    while time.perf_counter() - start < args.baseline_seconds:
        out = solve_laplace(fixed_t, values, (1, 1, 1), h, p["laplace_tolerance"], 50, "jacobi")
        h, sweeps, res = out.h, sweeps + out.iterations, out.residual
        if res < p["laplace_tolerance"]:
            break
    base = time.perf_counter() - start
    print(f"baseline  conv3d Jacobi  sweeps={sweeps}  seconds={base:.1f}  residual={res:.1e}"
          f"  ({'converged' if res < p['laplace_tolerance'] else 'NOT converged, stopped'})")
    print(f"ratio     baseline/ours >= {base / results['ball']:.1f}x (Laplace only for the "
          "baseline, and it had not converged)" if res >= p["laplace_tolerance"] else
          f"ratio     baseline/ours = {base / results['ball']:.1f}x")
    if args.memory_grid:
        grid, mb = peak_memory(args.memory_grid, args.threads)
        print(f"memory    grid={grid}^3  peak RSS={mb:.0f} MB (one frame, fresh process)")
    print(json.dumps({"grid": args.grid, "seconds_per_frame": results,
                      "baseline_seconds": base, "baseline_residual": res,
                      "ru_maxrss_self_MB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
                      / 1024}))


if __name__ == "__main__":
    main()
