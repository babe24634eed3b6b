"""Mesh stage timing: an organ-like ellipsoid, and every soft organ of the frog label map.

    python scripts/bench_mesh.py [--organs brain,heart,...]
Prints one line for the 128^3 ellipsoid (marching cubes + Instant Meshes + cleanup, best of
3), then one per soft organ of ../shared/data/frog (when present) on its own 1 x 1 x 1.5 mm
grid and resampled onto an oblique grid of 1.2 x 1.2 x 3 mm slices: seconds of `mesh` from
the label map's frame (component, topology repair, marching cubes, Instant Meshes, cleanup),
vertices, Euler characteristic before and after the repair, the mean distance of the mesh's
vertices from the mask's marching-cubes surface in voxels (goal <= 0.5 voxel, <= 5 s per
organ), the mean edge, and the distance of that surface from the mesh (mean, 95th percentile,
max in mm: how much of the organ the mesh follows; lobes and tails thinner than an edge are
cut off).
"""

import argparse
import time
from pathlib import Path

import nibabel as nib
import numpy as np

from bladder4d import config, phantom
from bladder4d.errors import BadInput
from bladder4d.geometry import rotation
from bladder4d.io.nifti import subgrid_affine
from bladder4d.mesh import mask_surface, quad_remesh
from bladder4d.mesh.surface import bounding_box
from bladder4d.pipeline import mesh_from

FROG = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "frog"
SOFT_ORGANS = {"brain": 2, "duodenum": 3, "eye white": 5, "heart": 6, "ileum": 7, "kidney": 8,
               "large intestine": 9, "liver": 10, "lung": 11, "spleen": 14, "stomach": 15}


def oblique_grid() -> np.ndarray:
    """Voxel axes of 1.2 x 1.2 x 3 mm slices turned 25 degrees about (1, 1, 0)."""
    out = np.eye(4)
    out[:3, :3] = rotation([1.0, 1.0, 0.0], 25) @ np.diag([1.2, 1.2, 3.0])
    return out


def organ_images(labels: np.ndarray, affine: np.ndarray, label: int):
    """The organ's mask cropped from the label map, and resampled onto :func:`oblique_grid`
    (the smoothed mask interpolated at the new voxel centres): two (mask, affine) pairs."""
    mask = labels == label
    box = bounding_box(mask, pad=3)
    crop = subgrid_affine(affine, [b.start for b in box])
    mask = mask[box]
    return (mask, crop), phantom.rasterised(mask, crop, oblique_grid(), smoothing_mm=0.5)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--organs", default=",".join(SOFT_ORGANS))
    args = ap.parse_args()
    n = 128
    g = np.indices((n, n, n)).astype(float) - (n - 1) / 2
    mask = (g[0] / 45) ** 2 + (g[1] / 35) ** 2 + (g[2] / 28) ** 2 <= 1
    times = []
    for _ in range(3):
        start = time.perf_counter()
        v, f = mask_surface(mask, np.eye(4), 0.5)
        mesh, record = quad_remesh(v, f, vertices=342)
        times.append(time.perf_counter() - start)
    print(f"mesh  grid={n}^3  vertices={len(mesh.vertices)}  quads={len(mesh.faces)}  "
          f"seconds={min(times):.2f} (best of 3)  distance_mean_mm="
          f"{record['surface_distance_mean_mm']:.3f}")
    if not FROG.exists():
        print(f"{FROG} not found: the frog organs are skipped")
        return
    img = nib.load(str(FROG / "frog_labels.nii.gz"))
    labels, affine = np.asarray(img.dataobj), np.asarray(img.affine, dtype=np.float64)
    cfg = config.load()
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        for organ in args.organs.split(","):
            for grid, (m, a) in zip(("1x1x1.5", "oblique 1.2x1.2x3"),
                                    organ_images(labels, affine, SOFT_ORGANS[organ]),
                                    strict=True):
                path = Path(tmp) / "organ.nii.gz"
                nib.save(nib.Nifti1Image(m.astype(np.uint8), a), str(path))
                start = time.perf_counter()
                try:
                    mesh, record, seq = mesh_from(path, cfg)
                except BadInput as exc:
                    print(f"{organ:16s} {grid:18s} refused after "
                          f"{time.perf_counter() - start:.2f} s: {str(exc)[-160:]}", flush=True)
                    continue
                seconds = time.perf_counter() - start
                repair = record["topology_repair"]
                print(f"{organ:16s} {grid:18s} seconds={seconds:.2f}  vertices="
                      f"{record['vertices']}  chi {repair['euler_before']} -> "
                      f"{record['euler_characteristic']}  distance="
                      f"{record['surface_distance_mean_mm'] / seq.spacing.min():.3f} voxel  "
                      f"edge={record['mean_edge_mm']:.1f} mm  surface_to_mesh mean/p95/max="
                      f"{record['surface_to_mesh_mean_mm']:.2f}/"
                      f"{record['surface_to_mesh_p95_mm']:.1f}/"
                      f"{record['surface_to_mesh_max_mm']:.0f} mm", flush=True)


if __name__ == "__main__":
    main()
