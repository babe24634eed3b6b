"""Before and after the topology repair: the frog's stomach label and its mesh.

    python scripts/plot_repair.py [--labels ../shared/data/frog/frog_labels.nii.gz]
        [-o docs/stomach_repair.png]

Left: the label's marching-cubes surface (a wall around a lumen, open at both ends, Euler
characteristic -184), cut in half along its longest axis so that the lumen shows. Right:
the mesh `bladder4d mesh --label 15` makes of it (the lumen filled, 326 quads), cut the same
way. Both in world mm, seen from the same direction.
"""

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import nibabel as nib  # noqa: E402
import numpy as np  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

from bladder4d.mesh.build import mesh_mask  # noqa: E402
from bladder4d.mesh.surface import largest_component, solid_surface  # noqa: E402

STOMACH = 15


def main() -> None:
    here = Path(__file__).resolve().parents[1]
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--labels", default=here.parent / "shared/data/frog/frog_labels.nii.gz")
    ap.add_argument("-o", "--output", default=here / "docs" / "stomach_repair.png")
    args = ap.parse_args()
    image = nib.load(str(args.labels))
    labels, affine = np.asarray(image.dataobj), np.asarray(image.affine, dtype=np.float64)
    label = largest_component(labels == STOMACH, "stomach")
    mesh, record = mesh_mask(labels == STOMACH, affine, name="stomach")
    verts, tris = solid_surface(label, affine, 0.5, 2)  # every second voxel: fewer facets
    centre = verts.mean(0)
    axes = np.linalg.svd(verts - centre, full_matrices=False)[2]  # principal directions
    view = axes[2]  # the cut faces the viewer: look along the shortest axis

    def half(points, faces):
        """The faces whose centres lie on the near side of the cut through the centre."""
        keep = ((points[faces].mean(1) - centre) @ view) > 0
        return points[faces[keep]]

    repair = record["topology_repair"]
    fig = plt.figure(figsize=(10, 4.6))
    for k, (polys, title) in enumerate((
            (half(verts, tris), f"label: a wall, Euler characteristic {repair['euler_before']}"),
            (half(mesh.vertices, mesh.faces),
             f"mesh: lumen filled, {len(mesh.faces)} quads, genus 0"))):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        shade = np.abs(np.cross(polys[:, 1] - polys[:, 0], polys[:, 2] - polys[:, 0]) @ view)
        shade = 0.35 + 0.6 * shade / (np.linalg.norm(np.cross(
            polys[:, 1] - polys[:, 0], polys[:, 2] - polys[:, 0]), axis=1) + 1e-12)
        ax.add_collection3d(Poly3DCollection(
            polys, facecolors=plt.get_cmap("bone")(shade), edgecolors="k" if k else "none",
            linewidths=0.2))
        lo, hi = verts.min(0), verts.max(0)
        span = (hi - lo).max() / 2
        for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), (lo + hi) / 2,
                             strict=True):
            setter(c - span, c + span)
        ax.view_init(*_angles(-view))
        ax.set_title(title, fontsize=10)
        ax.set_axis_off()
    fig.savefig(args.output, dpi=90, bbox_inches="tight")
    print(args.output)


def _angles(direction: np.ndarray) -> tuple[float, float]:
    """Matplotlib's (elevation, azimuth) in degrees of a camera looking along -direction."""
    x, y, z = direction / np.linalg.norm(direction)
    return float(np.degrees(np.arcsin(z))), float(np.degrees(np.arctan2(y, x)))


if __name__ == "__main__":
    main()
