"""The library's four stages on arrays: no files, no click.

    >>> import bladder4d
    >>> mesh, record = bladder4d.mesh_mask(masks[..., 0], affine)        # doctest: +SKIP
    >>> track = bladder4d.track(masks, affine, mesh)                       # doctest: +SKIP
    >>> f = [bladder4d.geodesic_feature(masks[..., t], affine, v)["geodesic"]
    ...      for t, v in enumerate(track.positions)]                       # doctest: +SKIP
    >>> r = bladder4d.correlate(np.stack(f))                              # doctest: +SKIP

Masks are boolean arrays (X, Y, Z) or (X, Y, Z, T) with a (4, 4) voxel -> world mm affine
(orthogonal voxel axes); every coordinate in and out is in world mm. The keyword parameters
and their defaults are the packaged ``paper.toml`` values (their names carry the units).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import nibabel as nib
import numpy as np

from bladder4d.analysis.correlation import pearson_over_time
from bladder4d.errors import BadInput
from bladder4d.features.geodesic import geodesic_field
from bladder4d.io.nifti import Sequence as MaskSequence
from bladder4d.io.nifti import check_affine
from bladder4d.mesh.build import mesh_mask
from bladder4d.mesh.quadmesh import QuadMesh
from bladder4d.tracking.sequence import TrackState, track_sequence

__all__ = ["correlate", "geodesic_feature", "mesh_mask", "track"]


def _sequence(masks, affine: np.ndarray) -> MaskSequence:
    """An in-memory mask sequence of (X, Y, Z, T) or a list of (X, Y, Z) masks."""
    data = np.stack([np.asarray(m) for m in masks], -1) if not isinstance(
        masks, np.ndarray) else np.asarray(masks)
    if data.ndim != 4:
        raise BadInput(f"masks: expected (X, Y, Z, T) or a list of (X, Y, Z), got {data.shape}")
    affine = check_affine(affine, "affine")
    image = nib.Nifti1Image(data.astype(np.uint8), affine)
    return MaskSequence([Path("<masks>")], data.shape[:3], data.shape[3], affine, None, None,
                        0.5, [image])


def track(
    masks: np.ndarray | Sequence[np.ndarray],
    affine: np.ndarray,
    mesh: QuadMesh,
    *,
    frames: range | None = None,
    on_frame: Callable[[TrackState], None] | None = None,
    device: str = "cpu",
    **options,
) -> TrackState:
    """Follow ``mesh`` (on the first of ``frames``, default all) through ``masks``.

    ``options`` are the keyword parameters of
    :func:`bladder4d.tracking.sequence.track_sequence` (``kernel_width_mm``,
    ``attachment_width_mm``, ``mode``, ...). Returns the state: ``positions`` (T, N, 3) mm,
    ``frames``, per-frame ``diagnostics`` (contour ``error`` in mm, seconds, ...), the
    affine starts and momenta, and the frames ``skipped`` (their mask empty). Runs in this
    process (``bladder4d track`` spreads the segments over worker processes, with the same
    numbers on one thread).
    """
    seq = _sequence(masks, affine)
    return track_sequence(seq, mesh, frames if frames is not None else range(seq.n_frames),
                          on_frame=on_frame, device=device, **options)


def geodesic_feature(mask: np.ndarray, affine: np.ndarray, points: np.ndarray,
                     **options) -> dict[str, np.ndarray]:
    """The geodesic feature f = R / G and the thickness G, L0, L1 (mm) at world ``points``
    (N, 3) of the organ in ``mask`` (X, Y, Z); also ``radius`` R (mm).

    ``options`` are the keyword parameters of :func:`bladder4d.features.geodesic_field`.
    """
    field = geodesic_field(np.asarray(mask, dtype=bool), check_affine(affine, "affine"),
                           **options)
    return {**field.sample(points), "radius": field.radius}


def correlate(maps: np.ndarray, reference: int = 0) -> np.ndarray:
    """(T,) Pearson correlation of each frame's feature map (T, N) with frame ``reference``'s
    (NaN where a map is constant)."""
    return pearson_over_time(maps, reference)



