"""Bias and spread of the geodesic feature on thick slices: a ball, and real organs.

    python scripts/bench_feature_slices.py [--by-direction] [--radii 10,20,30] [--smoothing S]
                                           [--organs heart,kidney,...]
A ball of radius 20 mm (or each of --radii) rasterised on 1 x 1 x s mm voxels (s = 1, 1.5,
2.5, 3); f sampled at 400 random points 0.5 mm inside its surface against the analytic
f = R / (R - (a - e)) of the digital ball (a from its volume, e the 1 mm erosion, R the
field's own radius). Prints the bias of the mean and the spread (standard deviation / mean)
per slice thickness, and with --by-direction where the spread comes from: the standard
deviation of G, L0 and L1 (mm) in bands of the direction's |z| (the poles are where the
slices cut the ball flat). --smoothing sets feature.surface_smoothing (0: the raw depth).

With --organs (frog organs of ../shared/data/frog, made genus 0 as bench_track_real.py
does): each organ resampled onto a 0.75 mm isotropic grid is the reference (its mesh's
vertices are the points, its feature, on that grid whatever its size, the reference value);
the same organ resampled onto
1 mm voxels (the baseline), onto 1 x 1 x 3 mm slices, aligned and turned 25 degrees about
(1, 1, 0), and onto 1 x 1 x 4 mm slices turned the same way gives the feature at the same
points. Printed: the mean
(bias) and standard deviation (spread) of the relative difference, per organ and grid.
"""

import argparse
import time

import numpy as np

from bladder4d import config
from bladder4d.features import geodesic_field


def ball_on_grid(radius_mm: float, spacing) -> tuple[np.ndarray, np.ndarray]:
    """A ball of ``radius_mm`` centred at the world origin, rasterised (voxel centres inside)
    on voxels of ``spacing`` (3,) mm with room for the feature's sphere: (mask, affine)."""
    spacing = np.asarray(spacing, dtype=np.float64)
    n = np.ceil(2 * 1.7 * radius_mm / spacing).astype(int) + 4
    centre = (n - 1) / 2
    offsets = [(np.indices(tuple(n))[d] - centre[d]) * spacing[d] for d in range(3)]
    affine = np.diag([*spacing, 1.0])
    affine[:3, 3] = -centre * spacing
    return sum(o**2 for o in offsets) <= radius_mm**2, affine


def real_organs(organs: list[str], params: dict) -> None:
    """The feature of each frog organ on thick slices against its 0.75 mm reference."""
    import sys
    from pathlib import Path

    from bladder4d import phantom
    from bladder4d.geometry import rotation
    from bladder4d.mesh.build import mesh_mask

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_track_real import ORGANS, frog_labels, organ_mask

    labels, affine = frog_labels("--organs")
    cfg = config.load()
    for organ in organs:
        mask, mask_affine = organ_mask(labels, affine, ORGANS[organ], cfg)
        reference, reference_affine = phantom.rasterised(
            mask, mask_affine, np.diag([0.75, 0.75, 0.75, 1.0]), smoothing_mm=0.5)
        points = mesh_mask(reference, reference_affine, name=organ)[0].vertices
        # the reference on its own 0.75 mm grid, however large (no working-grid bound)
        expected = geodesic_field(reference, reference_affine,
                                  **{**params, "max_cells": 0}).sample(points)["geodesic"]
        for thickness, degrees in ((1.0, 0), (3.0, 0), (3.0, 25), (4.0, 25)):
            grid = np.eye(4)
            grid[:3, :3] = rotation([1, 1, 0], degrees) @ np.diag([1.0, 1.0, thickness])
            f = geodesic_field(*phantom.rasterised(mask, mask_affine, grid, smoothing_mm=0.5),
                               **params).sample(points)["geodesic"]
            rel = f / expected - 1
            print(f"{organ:8s} 1 x 1 x {thickness} mm, turned {degrees:2d} deg: bias "
                  f"{100 * rel.mean():+.2f} %  spread {100 * rel.std():.2f} %", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--by-direction", action="store_true",
                    help="also the spread of G, L0, L1 by the direction's |z|")
    ap.add_argument("--radii", default="20",
                    help="ball radii in mm, e.g. 10,20,30 (default 20)")
    ap.add_argument("--smoothing", type=float, default=None,
                    help="feature.surface_smoothing instead of the configured one (0: the "
                         "raw depth)")
    ap.add_argument("--organs", default="",
                    help="also these frog organs against their 0.75 mm reference, e.g. "
                         "heart,kidney,liver,spleen")
    args = ap.parse_args()
    params = config.feature_options(config.load())
    if args.smoothing is not None:
        params["surface_smoothing"] = args.smoothing
    for a in map(float, args.radii.split(",")):
        ball_bench(a, params, args.by_direction)
    if args.organs:
        real_organs(args.organs.split(","), params)


def ball_bench(a: float, params: dict, by_direction: bool) -> None:
    """Bias and spread of f on a ball of radius ``a`` mm at each slice thickness."""
    rng = np.random.default_rng(0)
    for thickness in (1.0, 1.5, 2.5, 3.0):
        spacing = np.array([1.0, 1.0, thickness])
        mask, affine = ball_on_grid(a, spacing)
        started = time.perf_counter()
        field = geodesic_field(mask, affine, **params)
        u = rng.normal(size=(400, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        samples = field.sample(u * (a - 0.5))
        f = samples["geodesic"]
        a_digital = np.cbrt(mask.sum() * spacing.prod() * 3 / (4 * np.pi))
        expected = field.radius / (field.radius - a_digital + params["erosion_depth_mm"])
        print(f"ball {a:g} mm, 1 x 1 x {thickness} mm: bias "
              f"{100 * (f.mean() / expected - 1):+.2f} %  "
              f"spread {100 * f.std() / f.mean():.2f} %  "
              f"({time.perf_counter() - started:.1f} s)")
        if by_direction:
            uz = np.abs(u[:, 2])
            for lo, hi in ((0, 0.3), (0.3, 0.6), (0.6, 0.8), (0.8, 0.95), (0.95, 1.01)):
                band = (uz >= lo) & (uz < hi)
                print(f"    |z| {lo:.2f}-{min(hi, 1):.2f} ({band.sum():3d} points): std G "
                      f"{samples['thickness'][band].std():.3f}, L0 "
                      f"{samples['l0'][band].std():.3f}, L1 {samples['l1'][band].std():.3f} mm")


if __name__ == "__main__":
    main()
