"""The paper's density-robustness experiment: one shape contoured at voxel sizes 1, 3 and 7 mm;
our geodesic feature against the covariance curvature (k = 4) on each point set.

    python scripts/density_robustness.py [--sizes 1 3 7] [--threads 2]

The shape is an analytic ellipsoid (semi-axes 40, 28, 20 mm) with a Gaussian bump, sampled at
each voxel size; the contour points are the boundary voxel centres (as in the paper). Each
point of a coarse set is compared with the nearest point of the 1 mm set: the table gives the
mean relative difference of the feature to the 1 mm one, and the Pearson r between them. A
density-robust feature keeps both (small difference, high r) as the points thin out.
"""

import argparse

import numpy as np
import torch
from scipy.spatial import cKDTree

from bladder4d import config
from bladder4d.features import covariance_features, geodesic_field
from bladder4d.mesh.surface import boundary_voxel_centres

AXES = np.array([40.0, 28.0, 20.0])


def shape_mask(size: float) -> tuple[np.ndarray, np.ndarray]:
    """(mask, affine) of the ellipsoid with a bump on a grid of ``size`` mm voxels."""
    extent = AXES.max() + 12
    n = int(np.ceil(2 * extent / size)) + 1
    affine = np.diag([size, size, size, 1.0])
    affine[:3, 3] = -extent
    axis = np.arange(n) * size - extent
    x, y, z = np.meshgrid(axis, axis, axis, indexing="ij")
    r = np.sqrt((x / AXES[0]) ** 2 + (y / AXES[1]) ** 2 + (z / AXES[2]) ** 2)
    bump = 0.25 * np.exp(-((x - 20) ** 2 + (y - 10) ** 2) / (2 * 12.0**2)) * (z > 0)
    return r <= 1 + bump, affine


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=float, nargs="+", default=[1.0, 3.0, 7.0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--k", type=int, default=4)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    params = config.feature_options(config.defaults())
    results = {}
    for size in args.sizes:
        mask, affine = shape_mask(size)
        points = boundary_voxel_centres(mask, affine)
        geodesic = geodesic_field(mask, affine, **params).sample(points)["geodesic"]
        curvature = covariance_features(points, args.k)["curvature"]
        results[size] = (points, {"geodesic": geodesic, "curvature": curvature})
    ref_size = min(args.sizes)
    ref_points, ref = results[ref_size]
    tree = cKDTree(ref_points)
    print(f"shape: ellipsoid {AXES.tolist()} mm with a bump; reference: {ref_size:g} mm "
          f"({len(ref_points)} points); covariance k = {args.k}")
    print(f"{'voxel mm':>8} {'points':>7} | {'feature':>10} {'mean':>8} {'CV':>7} "
          f"{'rel.diff':>8} {'r':>6}")
    for size in args.sizes:
        points, feats = results[size]
        _, nearest = tree.query(points)
        for name in ("geodesic", "curvature"):
            f, f_ref = feats[name], ref[name][nearest]
            rel = np.abs(f - f_ref).mean() / np.abs(f_ref).mean()
            r = np.corrcoef(f, f_ref)[0, 1] if f.std() > 0 and f_ref.std() > 0 else float("nan")
            print(f"{size:8g} {len(points):7d} | {name:>10} {f.mean():8.4f} "
                  f"{f.std() / abs(f.mean()):7.3f} {rel:8.3f} {r:6.3f}")


if __name__ == "__main__":
    main()
