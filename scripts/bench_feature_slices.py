"""Bias and spread of the geodesic feature of a ball on thick slices.

    python scripts/bench_feature_slices.py
A ball of radius 20 mm rasterised on 1 x 1 x s mm voxels (s = 1, 1.5, 2.5, 3); f sampled at
400 random points 0.5 mm inside its surface against the analytic f = R / (R - (a - e)) of
the digital ball (a from its volume, e the 1 mm erosion, R the field's own radius). Prints
the bias of the mean and the spread (standard deviation / mean) per slice thickness, and
with --by-direction where the spread comes from: the standard deviation of G, L0 and L1 (mm)
in bands of the direction's |z| (the poles are where the slices cut the ball flat).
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--by-direction", action="store_true",
                    help="also the spread of G, L0, L1 by the direction's |z|")
    args = ap.parse_args()
    params = config.feature_options(config.load())
    a = 20.0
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
        print(f"1 x 1 x {thickness} mm: bias {100 * (f.mean() / expected - 1):+.2f} %  "
              f"spread {100 * f.std() / f.mean():.2f} %  "
              f"({time.perf_counter() - started:.1f} s)")
        if args.by_direction:
            uz = np.abs(u[:, 2])
            for lo, hi in ((0, 0.3), (0.3, 0.6), (0.6, 0.8), (0.8, 0.95), (0.95, 1.01)):
                band = (uz >= lo) & (uz < hi)
                print(f"    |z| {lo:.2f}-{min(hi, 1):.2f} ({band.sum():3d} points): std G "
                      f"{samples['thickness'][band].std():.3f}, L0 "
                      f"{samples['l0'][band].std():.3f}, L1 {samples['l1'][band].std():.3f} mm")


if __name__ == "__main__":
    main()
