"""The feature's working-grid bound (`feature.max_cells`): what it changes and what it saves.

    python scripts/bench_feature_budget.py [--organs liver,stomach,kidney,intestine]
                                           [--cells 128,192,256] [--threads 2] [--ball 80]
                                           [--grids own,oblique5]
Each frog organ (../shared/data/frog, made genus 0 as bench_track_real.py does) on its own
1 x 1 x 1.5 mm grid ("own") and rasterised onto oblique 0.8 x 0.8 x 5 mm slices
("oblique5"); the feature at the vertices of its mesh without a bound (max_cells = 0, today's
grid of the image's smallest voxel side) and with each bound of --cells: the mean and largest
|relative difference| of f over the vertices, their correlation, the working grid and the
seconds of one frame. A bound the organ does not reach changes nothing (printed as such).

A ball of radius --ball mm at 1 mm voxels (its sphere R = 1.6 a is 2R / 1 mm cells across)
against the analytic f = R / (R - a + e) at 400 points 0.5 mm inside its surface (a from the
digital ball's volume, e the erosion depth): the bias of the mean and the spread
(standard deviation / mean), without and with each bound.
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from bladder4d import config
from bladder4d.features import geodesic_field


def compare(mask, affine, points, params: dict, cells: list[int], name: str) -> None:
    """f at ``points`` with each bound against without, and the seconds of each."""
    started = time.perf_counter()
    free = geodesic_field(mask, affine, **{**params, "max_cells": 0}, name=name)
    seconds = time.perf_counter() - started
    reference = free.sample(points)["geodesic"]
    print(f"{name}: R {free.radius:.0f} mm, no bound: grid {free.diagnostics['grid']}, "
          f"{seconds:.1f} s", flush=True)
    for n in cells:
        started = time.perf_counter()
        field = geodesic_field(mask, affine, **{**params, "max_cells": n}, name=name)
        seconds = time.perf_counter() - started
        if field.diagnostics["grid"] == free.diagnostics["grid"]:
            print(f"  max_cells {n}: not reached (the same grid)")
            continue
        f = field.sample(points)["geodesic"]
        rel = np.abs(f / reference - 1)
        bias = f.mean() / reference.mean() - 1
        print(f"  max_cells {n}: voxel {field.diagnostics['working_voxel_mm']:.2f} mm, grid "
              f"{field.diagnostics['grid']}, {seconds:.1f} s; |df / f| mean "
              f"{100 * rel.mean():.2f} %, max {100 * rel.max():.2f} %, correlation "
              f"{np.corrcoef(f, reference)[0, 1]:.4f}, mean f {100 * bias:+.2f} %", flush=True)


def organs(names: list[str], grids: list[str], params: dict, cells: list[int]) -> None:
    from bladder4d import phantom
    from bladder4d.mesh.build import mesh_mask

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_track_real import ORGANS, frog_labels, lattice, organ_mask

    labels, affine = frog_labels("--organs")
    cfg = config.load()
    for organ in names:
        mask, mask_affine = organ_mask(labels, affine, ORGANS[organ], cfg)
        points = mesh_mask(mask, mask_affine, name=organ)[0].vertices
        for grid in grids:
            if grid == "own":
                on, on_affine = mask, mask_affine
            else:
                on, on_affine = phantom.rasterised(mask, mask_affine,
                                                   lattice("oblique 0.8x0.8x5"),
                                                   smoothing_mm=0.5)
            label = f"{organ} ({'1 x 1 x 1.5' if grid == 'own' else 'oblique 0.8 x 0.8 x 5'} mm)"
            compare(on, on_affine, points, params, cells, label)


def ball(a: float, params: dict, cells: list[int]) -> None:
    n = int(np.ceil(2 * 1.7 * a)) + 4
    c = (n - 1) / 2
    dist = np.sqrt(((np.indices((n, n, n)) - c) ** 2).sum(0))
    mask = dist <= a
    u = np.random.default_rng(0).normal(size=(400, 3))
    points = u / np.linalg.norm(u, axis=1, keepdims=True) * (a - 0.5) + c
    a_digital = np.cbrt(mask.sum() * 3 / (4 * np.pi))
    for n_cells in [0, *cells]:
        started = time.perf_counter()
        field = geodesic_field(mask, np.eye(4), **{**params, "max_cells": n_cells})
        seconds = time.perf_counter() - started
        f = field.sample(points)["geodesic"]
        expected = field.radius / (field.radius - a_digital + params["erosion_depth_mm"])
        print(f"ball {a:g} mm at 1 mm, max_cells {n_cells or 'none'}: grid "
              f"{field.diagnostics['grid']}, {seconds:.1f} s; bias "
              f"{100 * (f.mean() / expected - 1):+.2f} %, spread {100 * f.std() / f.mean():.2f} %",
              flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--organs", default="liver,stomach,kidney,intestine")
    ap.add_argument("--grids", default="own,oblique5", help="own and/or oblique5")
    ap.add_argument("--cells", default="128,192,256")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--ball", type=float, default=80.0, help="ball radius, mm (0: none)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    params = config.feature_options(config.load())
    cells = [int(c) for c in args.cells.split(",")]
    if args.ball > 0:
        ball(args.ball, params, cells)
    if args.organs:
        organs(args.organs.split(","), args.grids.split(","), params, cells)


if __name__ == "__main__":
    main()
