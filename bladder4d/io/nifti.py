"""NIfTI mask sequences read lazily through nibabel; the one place that owns voxel <-> world.

Everything downstream of this module speaks world millimetres (the NIfTI affine's frame).
"""

from __future__ import annotations

import functools
import glob as globmod
import gzip
import logging
import re
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import nibabel as nib
import numpy as np
from nibabel.affines import apply_affine, voxel_sizes

from bladder4d.errors import BadInput, EmptyFrame

log = logging.getLogger("bladder4d")

_TIME_UNITS_S = {"sec": 1.0, "msec": 1e-3, "usec": 1e-6}
# a NIfTI header may say that its affine is in metres or micrometres; everything here is mm
# ("unknown", as many tools write, is taken for mm)
_SPACE_UNITS_MM = {"meter": 1e3, "mm": 1.0, "micron": 1e-3}
# voxel sides (mm) outside this range are named in a warning: a header's unit is wrong there
# more often than an image is made of such voxels
PLAUSIBLE_VOXEL_MM = (0.01, 50.0)
# a mask resampled with a spline overshoots [0, 1] by a few tenths (ringing at its edge): read
# as a probability map; continuous values beyond this are an image or a distance map
MASK_OVERSHOOT = 0.5
# more distinct values than a label map of a body's organs has: an image's intensities
MAX_LABELS = 1000


def subgrid_affine(affine: np.ndarray, start) -> np.ndarray:
    """The (4, 4) voxel -> world affine of a sub-grid (a crop, or a padding where ``start``
    is negative) whose voxel 0 is voxel ``start`` (3,) of the grid of ``affine``."""
    out = np.array(affine, dtype=np.float64)
    out[:3, 3] = apply_affine(affine, np.asarray(start, dtype=np.float64))
    return out


def world_to_voxel(affine: np.ndarray, points: np.ndarray) -> np.ndarray:
    """World mm (..., 3) -> continuous voxel indices (..., 3) of the grid of ``affine``."""
    return apply_affine(np.linalg.inv(affine), points)


def check_affine(affine: np.ndarray, name: str) -> np.ndarray:
    """The (4, 4) affine of ``name`` as float64, refusing a singular, non-finite or sheared
    one: the voxel axes must be orthogonal (any rotation, flip and voxel sizes are fine),
    since the feature's stencils and the mesh's distances assume a box-shaped voxel."""
    affine = np.asarray(affine, dtype=np.float64)
    if not np.isfinite(affine).all() or abs(np.linalg.det(affine[:3, :3])) < 1e-12:
        raise BadInput(f"{name}: the affine is singular or not finite")
    axes = affine[:3, :3] / voxel_sizes(affine)
    if np.abs(axes.T @ axes - np.eye(3)).max() > 1e-4:
        raise BadInput(f"{name}: the affine is sheared (its voxel axes are not orthogonal); "
                       "resample the image onto an orthogonal grid first")
    return affine


def frame_range(text: str | None, n_frames: int) -> range:
    """Frames of a sequence of ``n_frames`` chosen by ``text``: ``K``, ``A:B`` or ``A:B:S``
    (Python slice semantics: B exclusive, either side may be empty, S the step > 0);
    ``None`` means every frame.

    >>> list(frame_range("0:12:4", 20))
    [0, 4, 8]
    """
    if text is None:
        return range(n_frames)
    parts = text.strip().split(":")
    try:
        if len(parts) > 3:
            raise ValueError
        values = [int(p) if p.strip() else None for p in parts]
    except ValueError:
        raise BadInput(f"--frames {text!r}: not K, A:B or A:B:S (whole numbers)") from None
    if len(values) == 1:
        if values[0] is None:
            raise BadInput(f"--frames {text!r}: not K, A:B or A:B:S (whole numbers)")
        values = [values[0], values[0] + 1 if values[0] != -1 else None]
    step = values[2] if len(values) == 3 and values[2] is not None else 1
    if step < 1:
        raise BadInput(f"--frames {text}: the step must be 1 or more")
    selected = range(*slice(values[0], values[1], step).indices(n_frames))
    if not selected:
        raise BadInput(f"--frames {text}: no frames selected (sequence has {n_frames})")
    return selected


def natural_key(text: str) -> list:
    """Sort key that orders ``frame2`` before ``frame10``."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", text)]


@dataclass
class Sequence:
    """A 4D sequence of binary masks, read one frame at a time.

    Attributes: ``shape`` (X, Y, Z) voxels, ``n_frames`` T, ``affine`` (4, 4) voxel index -> world
    mm, ``frame_interval`` seconds between frames or ``None`` when the header gives no time unit.
    """

    sources: list[Path]
    shape: tuple[int, int, int]
    n_frames: int
    affine: np.ndarray
    frame_interval: float | None
    label: int | None = None
    threshold: float = 0.5
    _images: list = field(default_factory=list, repr=False)

    @property
    def spacing(self) -> np.ndarray:
        """(3,) voxel sizes in mm."""
        return voxel_sizes(self.affine)

    @property
    def name(self) -> str:
        return str(self.sources[0]) if len(self.sources) == 1 else str(self.sources[0].parent)

    def raw_frame(self, t: int) -> np.ndarray:
        """The stored values of frame ``t`` as a float or integer array (X, Y, Z)."""
        if not 0 <= t < self.n_frames:
            raise BadInput(f"{self.name}: frame {t} out of range (0..{self.n_frames - 1})")
        try:
            if len(self._images) > 1:
                data = np.asarray(self._images[t].dataobj)
            else:
                shape = self._images[0].shape
                axis = _frame_axis(shape)  # t on it, 0 on the other axes beyond the third
                index = tuple(t if a == axis else 0 for a in range(3, len(shape)))
                data = np.asarray(self._images[0].dataobj[(slice(None),) * 3 + index])
        except Exception as exc:  # nibabel/gzip/zlib raise many types for a damaged file
            raise BadInput(
                f"{self.name}: cannot read frame {t} ({type(exc).__name__}: {exc}); "
                "truncated or corrupt file?"
            ) from None
        return data.reshape(self.shape)

    def frame(self, t: int) -> np.ndarray:
        """Boolean mask (X, Y, Z) of frame ``t``: ``== label`` if a label is set, else > threshold.

        Raises BadInput for NaN voxels or a label map without ``label``, and EmptyFrame (a
        BadInput) for a frame without the organ.
        """
        data = self.raw_frame(t)
        if np.issubdtype(data.dtype, np.floating) and np.isnan(data).any():
            raise BadInput(f"{self.name}: frame {t} contains NaN voxels")
        if self.label is not None:
            mask = data == self.label
            if not mask.any():
                raise EmptyFrame(f"{self.name}: label {self.label} not found in frame {t}")
            return mask
        # a third value anywhere (every voxel, in three passes and no sort: a label present
        # in a few voxels counts, and a 400-frame sequence pays milliseconds a frame)
        low, high = data.min(), data.max()
        several = bool(((data != low) & (data != high)).any())
        continuous = (several and np.issubdtype(data.dtype, np.floating)
                      and (low < 0 or high > 1) and not np.array_equal(data, np.round(data)))
        if continuous and (low < -MASK_OVERSHOOT or high > 1 + MASK_OVERSHOOT):
            # neither a mask, a probability map nor a label map stored as floats
            raise BadInput(
                f"{self.name}: frame {t} holds continuous values from {low:g} to {high:g} "
                "(an image or a distance map?): give a mask (0 / 1), a probability map in "
                "[0, 1] (inside above input.threshold) or a label map (integers, --label N)")
        if several and not continuous and (np.issubdtype(data.dtype, np.integer) or high > 1):
            values = np.unique(data)  # for the message only
            if len(values) > MAX_LABELS:  # an image's intensities, not organs
                raise BadInput(
                    f"{self.name}: frame {t} holds {len(values)} distinct values from {low:g} "
                    f"to {high:g} (an image, not a segmentation?): give the organ's mask, or "
                    "a label map with --label N")
            shown = ", ".join(str(v) for v in values[:8]) + (" ..." if len(values) > 8 else "")
            raise BadInput(
                f"{self.name}: frame {t} looks like a label map (values {shown}); "
                "choose an organ with --label N"
            )
        # two values: the higher is the organ when above 0 (a mask stored as 0.05 / 0.95 or
        # 1 / 2 too); more: the voxels above the threshold
        mask = data > self.threshold if several else (data == high) & (high > 0)
        if not mask.any():
            if low < 0:
                raise BadInput(f"{self.name}: frame {t} has no positive voxel (values "
                               f"{low:g} to {high:g}); the organ must be "
                               "marked by values above 0")
            raise EmptyFrame(f"{self.name}: frame {t} is empty (no voxel inside the mask): "
                             "check its segmentation")
        return mask

    def world(self, ijk: np.ndarray) -> np.ndarray:
        """Voxel indices (..., 3) -> world mm (..., 3)."""
        return apply_affine(self.affine, ijk)

    def to_voxel(self, xyz: np.ndarray) -> np.ndarray:
        """World mm (..., 3) -> continuous voxel indices (..., 3)."""
        return world_to_voxel(self.affine, xyz)


def _load(path: Path, keep_open: bool = False, verify: bool = True):
    """The NIfTI image at ``path``, its data not read; ``keep_open`` keeps the file open
    between reads (a 4D .nii.gz read frame after frame then decompresses each byte once,
    instead of from the start for every frame: 0.16 s a frame at the end of 400 small ones).
    nibabel reads a .nii.gz through indexed_gzip, whose index of the file makes a step back
    (a worker reading the reference frame between its segments) cost one frame, not the
    whole file again (``scripts/bench_io.py``). ``verify``: :func:`check_complete` first."""
    if not path.exists():
        raise BadInput(f"{path}: file not found")
    if path.is_dir():
        raise BadInput(f"{path}: is a folder with no NIfTI frames")
    try:
        img = nib.load(str(path), keep_file_open=keep_open)
    except Exception as exc:
        raise BadInput(f"{path}: not a readable NIfTI or MGH image ({exc})") from None
    if verify:
        check_complete(path, img)
    return img


@functools.lru_cache(maxsize=64)
def _decompressed_size(path: str, size: int, mtime_ns: int) -> int:
    """Bytes of a gzip file's data, by one streaming pass (gzip checks its CRC and length);
    keyed on the file's size and modification time too, so a changed file is read anew."""
    total = 0
    with gzip.open(path, "rb") as fh:
        while block := fh.read(1 << 24):
            total += len(block)
    return total


def check_complete(path: Path, img) -> None:
    """Refuse a truncated or corrupt image file before any work starts.

    One streaming pass: a ``.gz`` file is decompressed block by block (gzip checks its CRC and
    length at the end); the data must then be as long as the header says
    (offset + voxels x bytes per voxel). An uncompressed file is checked by its size.
    """
    proxy = img.dataobj  # nibabel's array proxy knows where the voxels start in the file
    header = img.header
    offset = getattr(proxy, "offset", header.get_data_offset())
    dtype = np.dtype(getattr(proxy, "dtype", header.get_data_dtype()))
    expected = int(offset) + int(np.prod(img.shape, dtype=np.int64)) * dtype.itemsize
    try:
        if str(path).lower().endswith((".gz", ".mgz")):  # .mgz: FreeSurfer's gzipped MGH
            info = path.stat()  # a file read through once in this process is not read again
            size = _decompressed_size(str(path.resolve()), info.st_size, info.st_mtime_ns)
        else:
            size = path.stat().st_size
    except (OSError, EOFError, zlib.error) as exc:
        raise BadInput(f"{path}: truncated or corrupt file ({type(exc).__name__}: {exc})"
                       ) from None
    if size < expected:
        raise BadInput(f"{path}: truncated file: {size} bytes of image data, the header "
                       f"needs {expected}")


def _spatial_unit(img) -> str:
    try:
        return img.header.get_xyzt_units()[0]
    except Exception:  # MGH and other formats: mm
        return "mm"


def _affine_in_mm(img) -> np.ndarray:
    """A nibabel image's (4, 4) affine with a NIfTI header's metres or micrometres as mm."""
    affine = np.array(img.affine, dtype=np.float64)
    affine[:3] *= _SPACE_UNITS_MM.get(_spatial_unit(img), 1.0)
    return affine


def world_affine(img, name: str) -> np.ndarray:
    """The (4, 4) voxel -> world affine of a nibabel image in mm (:func:`check_affine`): a
    NIfTI header whose spatial unit is metres or micrometres has its affine scaled to mm;
    voxels outside :data:`PLAUSIBLE_VOXEL_MM` are named in a warning."""
    affine = check_affine(_affine_in_mm(img), name)
    sizes = voxel_sizes(affine)
    if sizes.max() > PLAUSIBLE_VOXEL_MM[1] or sizes.min() < PLAUSIBLE_VOXEL_MM[0]:
        log.warning("%s: voxels of %s mm (the header's spatial unit: %s); if that is not "
                    "the image's size, fix the header's unit or affine", name,
                    " x ".join(f"{v:.3g}" for v in sizes), _spatial_unit(img))
    return affine


def _time_interval(img) -> float | None:
    try:
        unit = img.header.get_xyzt_units()[1]
        step = float(img.header["pixdim"][4])
    except Exception:
        return None
    if unit in _TIME_UNITS_S and step > 0:
        return step * _TIME_UNITS_S[unit]
    return None


def frame_files(source: str | Path) -> list[Path] | None:
    """The 3D frame files of a folder (``*.nii``, ``*.nii.gz`` in it) or a glob pattern
    (``"frames/f*.nii.gz"``), in natural order; ``None`` when ``source`` is one file."""
    text = str(source)
    path = Path(text)
    if path.is_dir():
        pattern = str(path / "*.nii*")
    elif not path.exists() and any(ch in text for ch in "*?["):
        pattern = text
    else:
        return None
    return sorted((Path(p) for p in globmod.glob(pattern) if Path(p).is_file()),
                  key=lambda p: natural_key(p.name))


def frame_masks(seq: Sequence) -> Iterator[np.ndarray]:
    """Every frame's mask (X, Y, Z) bool as :meth:`Sequence.frame` reads it, an empty frame
    as all outside."""
    for t in range(seq.n_frames):
        try:
            yield seq.frame(t)
        except EmptyFrame:
            yield np.zeros(seq.shape, dtype=bool)


def mask_digest(masks: Iterable[np.ndarray]) -> str:
    """Hex SHA-256 of a sequence's masks (X, Y, Z) bool (:func:`frame_masks`), their shape and
    count included: the same for the same masks whatever the file's format, compression or
    data type."""
    import hashlib

    digest, count, shape = hashlib.sha256(), 0, ()
    for mask in masks:
        digest.update(np.packbits(mask).tobytes())
        count, shape = count + 1, mask.shape
    digest.update(np.array([*shape, count], dtype=np.int64).tobytes())
    return digest.hexdigest()


def open_sequence(
    source: str | Path, label: int | None = None, threshold: float = 0.5, *,
    verify: bool = True,
) -> Sequence:
    """Open a 4D NIfTI, a 3D NIfTI (one frame), or a folder/glob of 3D NIfTI frames.

    Only headers are read here; frames are read on demand by :meth:`Sequence.frame`.
    ``verify``: refuse a truncated or corrupt file now (:func:`check_complete`, one pass
    through a compressed file's data); False where the file was checked already.
    """
    if label is not None and label <= 0:
        raise BadInput(f"--label {label}: 0 and below are a label map's background; give the "
                       "organ's label (1 or more)")
    files = frame_files(source)
    path = Path(source)
    if files is not None:
        if not files:
            raise BadInput(f"{source}: no NIfTI frames (*.nii, *.nii.gz) found")
        images = [_load(p, verify=verify) for p in files]
        shapes = {img.shape for img in images}
        if len(shapes) != 1 or len(images[0].shape) != 3:
            raise BadInput(f"{source}: frames must all be 3D with one shape, got {sorted(shapes)}")
        affine = world_affine(images[0], str(files[0]))
        for p, img in zip(files[1:], images[1:], strict=True):
            if not np.allclose(_affine_in_mm(img), affine, atol=1e-4):
                raise BadInput(f"{p}: affine differs from the first frame's")
        return Sequence(files, tuple(images[0].shape), len(files), affine,
                        _time_interval(images[0]), label, threshold, images)
    img = _load(path, keep_open=True, verify=verify)
    shape = img.shape
    not_a_series = BadInput(f"{path}: expected a 3D or 4D image, got {len(shape)}-D shape "
                            f"{shape}")
    if len(shape) < 3:
        raise not_a_series
    try:
        axis = _frame_axis(shape)
    except ValueError:
        raise not_a_series from None
    if min(shape[:3]) < 2:
        raise BadInput(f"{path}: image is flat (shape {shape}); a 3D mask is needed")
    n_frames = shape[axis] if axis is not None else 1
    if n_frames < 1:
        raise BadInput(f"{path}: image has no frames")
    affine = world_affine(img, str(path))
    # the header's time step belongs to its fourth axis: frames along a later one have none
    return Sequence([path], tuple(shape[:3]), n_frames, affine,
                    _time_interval(img) if axis in (3, None) else None, label, threshold,
                    [img])


def _frame_axis(shape: tuple[int, ...]) -> int | None:
    """The axis of the frames in an image of ``shape`` (X, Y, Z, ...): the one beyond the
    third longer than 1, else the fourth; None for a 3D image. Axes of length 1 are read
    through: (X, Y, Z, 1, T) and (X, Y, Z, T, 1), as some tools write a series, are the 4D
    (X, Y, Z, T). ValueError when two axes beyond the third are longer than 1."""
    long = [a for a in range(3, len(shape)) if shape[a] != 1]
    if len(long) > 1:
        raise ValueError(f"frames along axes {long}")
    return long[0] if long else (3 if len(shape) > 3 else None)
