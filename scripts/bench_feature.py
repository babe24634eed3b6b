"""Feature stage timing: the geodesic feature of a ball at a stated grid, converged, beside a
plain conv3d Jacobi baseline (the authors' fixed-sweep style) at the same tolerance.

    python scripts/bench_feature.py [--grid 128] [--threads 2] [--baseline-seconds 120]
Prints per-frame seconds and iterations for ours, and the baseline's sweeps and time (the
baseline is stopped after --baseline-seconds and its residual reported).
"""

import argparse
import time

import numpy as np
import torch

from bladder4d import config
from bladder4d.features.geodesic import geodesic_field
from bladder4d.features.laplace import solve_laplace


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--grid", type=int, default=128, help="working grid size (voxels a side)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--baseline-seconds", type=float, default=60.0)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    p = config.defaults()["feature"]
    # a ball whose R = 1.6 a sphere box (+margins) is the requested grid
    a = (args.grid / 2 - p["margin"] - 2) / 1.6
    n = int(2 * a + 8)
    g = np.indices((n, n, n)).astype(float) - (n - 1) / 2
    mask = (g**2).sum(0) <= a**2
    start = time.perf_counter()
    field = geodesic_field(mask, np.eye(4), p)
    ours = time.perf_counter() - start
    d = field.diagnostics
    print(f"ours      grid={d['grid']}  seconds/frame={ours:.2f}  cg_iterations="
          f"{d['laplace_iterations']}  residual={d['laplace_residual']:.1e}  "
          f"l0_sweeps={d['l0_sweeps']}  l1_sweeps={d['l1_sweeps']}")
    # baseline: plain Jacobi with conv3d from h = 0 in the shell, same boundaries
    shape = tuple(d["grid"])
    c = (np.array(shape) - 1) / 2
    gg = np.indices(shape).astype(float)
    dist = np.sqrt(((gg - c.reshape(3, 1, 1, 1)) ** 2).sum(0))
    inner = dist <= a - 1
    fixed = inner | (dist >= field.radius)
    fixed[[0, -1]] = fixed[:, [0, -1]] = fixed[:, :, [0, -1]] = True
    values = torch.as_tensor(np.where(inner, 0.0, p["outer_value"]), dtype=torch.float32)
    fixed_t = torch.as_tensor(fixed)
    start, sweeps, res = time.perf_counter(), 0, float("inf")
    h = torch.zeros_like(values)
    while time.perf_counter() - start < args.baseline_seconds:
        out = solve_laplace(fixed_t, values, (1, 1, 1), h, p["laplace_tolerance"], 200, "jacobi")
        h, sweeps, res = out.h, sweeps + out.iterations, out.residual
        if res < p["laplace_tolerance"]:
            break
    base = time.perf_counter() - start
    print(f"baseline  conv3d Jacobi  sweeps={sweeps}  seconds={base:.1f}  residual={res:.1e}"
          f"  ({'converged' if res < p['laplace_tolerance'] else 'NOT converged, stopped'})")
    print(f"ratio     baseline/ours >= {base / ours:.1f}x (Laplace only for the baseline)")


if __name__ == "__main__":
    main()
