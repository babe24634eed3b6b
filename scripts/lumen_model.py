"""How far a lumen model would take the frog's stomach, which `mesh` refuses.

    python scripts/lumen_model.py [--labels ../shared/data/frog/frog_labels.nii.gz]

The stomach label is a ~3 mm wall whose lumen is labelled background and open at both ends:
no closing or opening within the topology repair's limits makes it genus 0. Here each
candidate closing (mm) is followed by every slice's holes filled along each axis, twice (the
lumen filled, its openings capped). Prints per closing radius the Euler characteristic
reached, the voxels added, and how far the new outer surface lies from the label's (mean,
95th percentile and max, mm; the max is at the capped openings).
"""

import argparse
from pathlib import Path

import nibabel as nib
import numpy as np
from scipy import ndimage

from bladder4d.geometry import TriangleSurface
from bladder4d.io.nifti import subgrid_affine, voxel_sizes
from bladder4d.mesh.surface import bounding_box, largest_component, solid_surface
from bladder4d.mesh.topology import euler_characteristic, morphology

STOMACH = 15


def slice_holes_filled(mask: np.ndarray, rounds: int = 2) -> np.ndarray:
    """``mask`` with the holes of every 2D slice filled, along each axis in turn."""
    for _ in range(rounds):
        for axis in range(3):
            moved = np.moveaxis(mask, axis, 0).copy()
            for k in range(moved.shape[0]):
                moved[k] = ndimage.binary_fill_holes(moved[k])
            mask = np.moveaxis(moved, 0, axis)
    return mask


def main() -> None:
    here = Path(__file__).resolve().parents[1]
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--labels", default=here.parent / "shared/data/frog/frog_labels.nii.gz")
    args = ap.parse_args()
    image = nib.load(str(args.labels))
    solid = largest_component(np.asarray(image.dataobj) == STOMACH, "stomach")
    box = bounding_box(solid, pad=8)
    solid = solid[box]
    affine = subgrid_affine(image.affine, [b.start for b in box])
    spacing = voxel_sizes(affine)
    label_surface = solid_surface(solid, affine, 0.5)
    print(f"label: {solid.sum()} voxels, Euler characteristic "
          f"{euler_characteristic(*label_surface)}")
    reference = TriangleSurface(*label_surface)
    for radius in (0.0, 1.5, 2.0, 3.0, 4.0, 5.0):
        closed = morphology(solid, spacing, radius, "closing") if radius else solid
        model = largest_component(slice_holes_filled(closed), "stomach")
        verts, tris = solid_surface(model, affine, 0.5)
        d = reference.distance(verts)
        added = 100 * (model & ~solid).sum() / solid.sum()
        print(f"closing {radius:.1f} mm + slice fills: Euler characteristic "
              f"{euler_characteristic(verts, tris)}, {added:.0f} % voxels added, outer "
              f"surface from the label's: mean {d.mean():.2f}, p95 "
              f"{np.percentile(d, 95):.2f}, max {d.max():.2f} mm")


if __name__ == "__main__":
    main()
