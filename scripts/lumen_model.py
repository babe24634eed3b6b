"""How far the lumen fill moves a wall's outer surface: the frog's stomach.

    python scripts/lumen_model.py [--labels ../shared/data/frog/frog_labels.nii.gz]

The stomach label is a ~3 mm wall whose lumen is labelled background and open at both ends;
`mesh` meshes it as the organ the wall bounds (closing, then every slice's holes filled:
see *Hollow organs labelled by their wall* in docs/choices.md). For the stomach on its own
1 x 1 x 1.5 mm grid and on oblique 1.2 x 1.2 x 3 mm slices, prints the repair chosen
(closing radius, Euler characteristic, voxels of the lumen and beyond it, seconds) and how
far the repaired solid's surface lies from the label's (mean, 95th percentile and max, mm;
the max is at the capped openings, where the label's inner wall is the nearest surface).
"""

import argparse
import time
from pathlib import Path

import nibabel as nib
import numpy as np

from bladder4d.geometry import TriangleSurface
from bladder4d.mesh.surface import largest_component, solid_surface
from bladder4d.mesh.topology import organ_surface

STOMACH = 15


def main() -> None:
    import sys

    here = Path(__file__).resolve().parents[1]
    sys.path.insert(0, str(here / "scripts"))
    from bench_mesh import organ_images

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--labels", default=here.parent / "shared/data/frog/frog_labels.nii.gz")
    args = ap.parse_args()
    image = nib.load(str(args.labels))
    labels, affine = np.asarray(image.dataobj), np.asarray(image.affine, dtype=np.float64)
    for grid, (mask, grid_affine) in zip(("1x1x1.5", "oblique 1.2x1.2x3"),
                                         organ_images(labels, affine, STOMACH), strict=True):
        label = largest_component(mask, "stomach")
        started = time.perf_counter()
        solid, (verts, _), record = organ_surface(mask, grid_affine, smoothing_mm=0.5,
                                                  topology="auto", vertices=342,
                                                  name="stomach")
        seconds = time.perf_counter() - started
        d = TriangleSurface(*solid_surface(label, grid_affine, 0.5)).distance(verts)
        beyond = record["voxels_changed"] - record["lumen_voxels"]
        print(f"{grid}: {record['operation']} after a closing of {record['radius_mm']:.1f} mm, "
              f"Euler characteristic {record['euler_before']} -> {record['euler_after']}, "
              f"lumen {record['lumen_voxels']} voxels ({record['lumen_voxels'] / label.sum():.0%} "
              f"of the wall), {beyond} beyond it, {seconds:.1f} s; surface from the label's: "
              f"mean {d.mean():.2f}, p95 {np.percentile(d, 95):.2f}, max {d.max():.2f} mm")


if __name__ == "__main__":
    main()
