"""Run ANTs SyN (antspyx) on mask frame pairs and carry points along (a peer of bladder4d).

Runs in ANTs' own virtual environment (../shared/peers/ants.md), not bladder4d's:

    python3 -m venv ~/ants-env && ~/ants-env/bin/pip install antspyx nibabel h5py pandas
    ~/ants-env/bin/python scripts/ants_pairs.py IN.npz OUT.npz

IN.npz: ``points`` (N, 3) world mm (RAS, nibabel's frame) on frame 0, ``affine`` (4, 4),
``frame_0`` and ``frame_<t>`` (X, Y, Z) uint8 masks for the listed ``targets`` (K,). Each pair
0 -> t is registered with ``type_of_transform="SyN"`` (an affine stage, then SyN) on the
masks smoothed by a 1 mm Gaussian; OUT.npz: ``tracked`` (K, N, 3) and ``seconds`` (K,).
"""

import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    import ants  # noqa: PLC0415 (only in ANTs' environment)
    import nibabel as nib
    import pandas as pd
    from scipy import ndimage

    data = np.load(sys.argv[1])
    affine = data["affine"]
    spacing = np.sqrt((affine[:3, :3] ** 2).sum(0))

    def image(mask, folder, name):
        smooth = ndimage.gaussian_filter(mask.astype(np.float32), 1.0 / spacing)
        path = Path(folder) / f"{name}.nii.gz"
        nib.save(nib.Nifti1Image(smooth, affine), str(path))
        return ants.image_read(str(path))

    lps = np.array([-1.0, -1.0, 1.0])  # ITK's physical space is LPS
    points = pd.DataFrame(data["points"] * lps, columns=["x", "y", "z"])
    tracked, seconds = [], []
    with tempfile.TemporaryDirectory() as folder:
        moving = image(data["frame_0"], folder, "frame_0")
        for t in data["targets"]:
            fixed = image(data[f"frame_{t}"], folder, f"frame_{t}")
            started = time.perf_counter()
            # the transforms go to the temporary folder (antspyx's default leaves them in /tmp)
            reg = ants.registration(fixed=fixed, moving=moving, type_of_transform="SyN",
                                    outprefix=str(Path(folder) / f"pair_{t}_"))
            moved = ants.apply_transforms_to_points(3, points, reg["invtransforms"],
                                                    whichtoinvert=[True, False])
            seconds.append(time.perf_counter() - started)
            tracked.append(moved[["x", "y", "z"]].to_numpy() * lps)
    np.savez(sys.argv[2], tracked=np.array(tracked), seconds=np.array(seconds))


if __name__ == "__main__":
    main()
