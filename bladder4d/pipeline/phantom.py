"""The phantom stage: a known-motion sequence and its truth file."""

from __future__ import annotations

import logging
from pathlib import Path

import nibabel as nib
import numpy as np

from bladder4d import phantom as phantom_mod
from bladder4d.errors import BadInput
from bladder4d.io import atomic_path, open_sequence, write_stage
from bladder4d.io.nifti import mask_digest
from bladder4d.mesh.surface import has_thick_slices
from bladder4d.pipeline.common import check_outputs
from bladder4d.pipeline.mesh import organ_of_frame

log = logging.getLogger("bladder4d")


# a frame holding less than this share of the volume the motion gives it has lost the organ
KEPT_VOLUME = 0.5


def check_organ_kept(frames: np.ndarray, motion: phantom_mod.Motion, mask_voxels: int,
                     name: str) -> None:
    """Refuse frames (X, Y, Z, T) of a known ``motion`` that lose the organ, a mask of
    ``mask_voxels`` voxels of the frames' size: a frame with fewer than :data:`KEPT_VOLUME`
    of the voxels that the motion's linear part leaves it (the volume ratio det L(t); a push
    moves volume about rather than making it). An organ a few voxels across is smoothed and
    pushed out of its frames (the push is mm, at least 8 mm wide), and such frames do not
    show the truth's motion."""
    counts = frames.reshape(-1, frames.shape[-1]).astype(bool).sum(0)
    ratio = np.abs(np.linalg.det(motion.linear))
    lost = np.nonzero(counts < KEPT_VOLUME * ratio * mask_voxels)[0]
    if len(lost):
        t = int(lost[0])
        raise BadInput(f"{name}: frame {t} keeps {counts[t]} of the mask's {mask_voxels} "
                       f"voxels where the motion keeps {100 * ratio[t]:.0f} % of its volume: "
                       "the organ is too small for this motion (its push and the frames' "
                       "smoothing are mm), and the frames would not show it")


def make_phantom(output: Path, truth: Path, config: dict, source: Path | None = None,
                 motion: str | None = None, label: int | None = None, frame: int = 0) -> dict:
    """Write a phantom 4D NIfTI and its ground-truth motion file.

    Without ``source`` or ``motion``: the analytic bladder-like phantom of ``[phantom]``. With
    ``source`` (a mask, its ``frame``, or ``label`` of a label map): that organ moved by the
    ``motion`` preset of :data:`bladder4d.phantom.MOTIONS` (default ``breathing``), on the
    source's own grid (cropped to the organ's reach), for ``[phantom]`` frames and period;
    with ``motion`` alone, the built-in organ at rest moved so on its own grid. All get the
    segmentation noise of ``[phantom]`` (``jitter`` mm of smooth boundary offset, ``noise``
    voxel flips); a moved organ's frames lie on its voxels moved by ``grid_offset`` of a voxel
    along each axis.
    """
    p = config["phantom"]
    check_outputs([output, truth], [source])
    if Path(output).resolve() == Path(truth).resolve():
        raise BadInput(f"{truth}: the truth file would overwrite the sequence; give --truth")
    if motion is not None and motion not in phantom_mod.MOTIONS:
        raise BadInput(f"--motion {motion}: choose from {', '.join(phantom_mod.MOTIONS)}")
    if source is None and min(p["shape"]) < 16:
        raise BadInput("phantom: need a grid of at least 16 voxels a side")
    if source is None and motion is None:
        if p["grid_offset"]:
            raise BadInput("--grid-offset moves the frames of --from MASK or of a --motion; "
                           "the built-in phantom's own motion is drawn on its grid")
        frames, affine, known = phantom_mod.make_frames(p)
        sources = [output]
    else:
        motion = motion or "breathing"
        if source is None:  # the built-in organ at rest, without its noise
            solid, rest_affine = phantom_mod.rest_mask(p)
            what, sources = f"the built-in phantom: --motion {motion}", [output]
        else:
            seq = open_sequence(source, label=label, threshold=config["input"]["threshold"])
            if not 0 <= frame < seq.n_frames:
                raise BadInput(f"{source}: frame {frame}: the sequence has {seq.n_frames}")
            solid, _, _ = organ_of_frame(seq, config, frame, source)
            rest_affine = seq.affine
            what, sources = f"{source}: --motion {motion}", [source, output]
            if not p["grid_offset"] and has_thick_slices(seq.spacing, phantom_mod.THICK_SLICES):
                # said before the frames are drawn (minutes for a large organ): frame 0 then
                # gives the mask back, whose contour is the source's own, without the
                # resampling that every later frame, and every frame of a real scan, goes
                # through (docs/accuracy.md, *Where the slices fall on the organ*)
                log.warning("%s: on slices of %.3g mm against %.3g mm pixels, frame 0 gives "
                            "the mask back, where tracking scores better than on frames placed "
                            "elsewhere on the slices (by a median 10-22 %% on 3-5 mm slices): "
                            "score --grid-offset 0.25, 0.5 and 0.75 too", source,
                            float(np.max(seq.spacing)), float(np.min(seq.spacing)))
        known = phantom_mod.organ_motion(solid, rest_affine, motion, p["frames"], p["period"],
                                         seed=p["seed"])
        frames, affine = phantom_mod.moving_frames(
            solid, rest_affine, known, jitter_mm=p["jitter"],
            jitter_length_mm=p["jitter_length"], flips=p["noise"], seed=p["seed"],
            grid_offset=p["grid_offset"])
        check_organ_kept(frames, known, int(solid.sum()), what)
    img = nib.Nifti1Image(frames, affine)
    img.header.set_xyzt_units("mm", "sec")
    img.header["pixdim"][4] = p["frame_interval"]
    img.header.set_qform(affine, code=1)
    img.header.set_sform(affine, code=1)
    suffix = ".nii.gz" if str(output).endswith(".gz") else ".nii"
    with atomic_path(output) as tmp:
        staged = tmp.with_name(tmp.name + suffix)
        try:
            nib.save(img, str(staged))
            staged.replace(tmp)
        finally:
            staged.unlink(missing_ok=True)
    # the masks' own digest too: the sequence converted to another format or data type is
    # still this truth's (score and run --truth accept it); frames of 0 and 1 read as > 0
    masks = mask_digest(frames[..., t] > 0 for t in range(frames.shape[-1]))
    write_stage(truth, "phantom_truth", {**known.to_arrays(), "affine": affine},
                config={"phantom": p}, sources=sources,
                attrs={"motion": motion if motion is not None else "phantom",
                       "masks_sha256": masks})
    return {"output": str(output), "truth": str(truth), "frames": int(p["frames"]),
            "shape": list(frames.shape[:3]), "voxels_frame0": int(frames[..., 0].sum()),
            **({"grid_offset": float(p["grid_offset"])} if motion is not None else {})}
