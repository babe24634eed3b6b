"""HDF5 stage files: the contract between stages (see docs/formats.md).

Every file carries provenance attrs: ``bladder4d_version``, ``format_version``, ``stage``,
``command``, ``config`` (JSON), ``source`` / ``source_sha256`` (JSON lists, one per input) and
``created`` (ISO 8601). Writes are atomic.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import io
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from bladder4d import FORMAT_VERSION, __version__
from bladder4d.errors import BadInput
from bladder4d.io.atomic import atomic_path
from bladder4d.io.nifti import frame_files

STAGES = ("phantom_truth", "mesh", "track", "features", "correlation", "score")

# The unit of every dataset, stored as its ``units`` attribute ("1": dimensionless; "count";
# "index": indices into another dataset). Looked up by full name, then by the last part.
UNITS = {
    "vertices": "mm", "trajectories": "mm", "trajectories_registered": "mm",
    "temporal_shift": "mm", "track_temporal_shift": "mm", "faces": "index", "frames": "frame",
    "skipped_frames": "frame",
    "affine": "mm", "grid_shape": "voxel", "error": "mm", "affine_start": "mm",
    "momenta": "mm", "control_vertices": "index", "geodesic": "1", "thickness": "mm",
    "l0": "mm", "l1": "mm",
    "radius": "mm", "strain": "1", "area_ratio": "1", "elongation": "1",
    "mask_volume": "mm^3", "track_error": "mm", "track_error_back": "mm", "truth_error": "mm",
    "track_border_voxels": "count",
    "vertex_error_mean": "mm",
    "vertex_error_max": "mm", "vertex_error_across": "mm", "affine_start_error_mean": "mm",
    "registered_error_mean": "mm",
    "vertex_error_along": "mm", "strain_error": "1", "strain_true": "1",
    "area_ratio_error": "1", "area_change_true": "1", "geodesic_error": "1",
    "geodesic_change_true": "1", "geodesic_correlation_tracked": "1",
    "geodesic_correlation_true": "1", "covariance/omnivariance": "mm^2",
    "anisotropy": "1", "linearity": "1", "planarity": "1", "sphericity": "1",
    "curvature": "1", "error_max": "mm", "error_p95": "mm", "error_back": "mm", "loss": "mm^2",
    "attachment": "mm^2", "iterations": "count", "seconds": "s", "retries": "count",
    "inverted_quads": "count", "repair_voxels": "count", "border_voxels": "count",
    "laplace_iterations": "count", "working_voxel_mm": "mm",
    "laplace_residual": "1", "laplace_seconds": "s", "l0_sweeps": "count", "l1_sweeps": "count",
    "length_change": "mm", "erosion": "mm or count (cross erosion)",
    "motion/centre": "mm", "motion/linear": "1", "motion/amplitude": "1",
    "motion/push_centre": "mm", "motion/push_direction": "1", "motion/push_width": "mm",
    "motion/twist": "rad", "motion/twist_axis": "1", "motion/drift": "mm",
}
UNIT_PREFIXES = {"correlation/": "1", "regional/": "1", "deformation/": "1"}


def unit_of(key: str) -> str:
    """The unit of dataset ``key`` (see :data:`UNITS`); KeyError for an unknown dataset."""
    if key in UNITS:
        return UNITS[key]
    for prefix, unit in UNIT_PREFIXES.items():
        if key.startswith(prefix):
            return unit
    return UNITS[key.rsplit("/", 1)[-1]]


def sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes (a folder or glob of frames: of its frames in order)."""
    digest = hashlib.sha256()
    files = frame_files(path)
    for file in [Path(path)] if files is None else files:
        with open(file, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                digest.update(block)
    return digest.hexdigest()


@dataclass
class StageFile:
    """A stage file read back: ``data`` maps dataset paths ("covariance/planarity") to arrays."""

    path: Path
    stage: str
    data: dict[str, np.ndarray]
    attrs: dict[str, Any]
    units: dict[str, str] = field(default_factory=dict)
    descriptions: dict[str, str] = field(default_factory=dict)

    @property
    def config(self) -> dict:
        return json.loads(self.attrs.get("config", "{}"))

    def __getitem__(self, key: str) -> np.ndarray:
        try:
            return self.data[key]
        except KeyError:
            raise BadInput(f"{self.path}: missing dataset /{key}") from None


def write_stage(
    path: str | Path,
    stage: str,
    data: dict[str, np.ndarray],
    *,
    config: dict | None = None,
    sources: list[str | Path] = (),
    attrs: dict[str, Any] | None = None,
    units: dict[str, str] | None = None,
) -> Path:
    """Write ``data`` (dataset path -> array) and provenance to ``path`` atomically.

    Every dataset gets a ``units`` attribute: ``units[key]`` when given (e.g. the time axis,
    "s" or "frame"), else :func:`unit_of`. ``attrs`` are file attributes (dicts and lists as
    JSON); a dataset's own ``description`` can be given as ``attrs["descriptions"][key]``.
    """
    attrs = dict(attrs or {})
    descriptions = attrs.pop("descriptions", {})
    assert stage in STAGES, stage
    path = Path(path)
    digests = json.dumps([sha256(s) for s in sources])  # inputs read before the output opens
    # built in memory, then written with plain file writes: a full disk then fails as one
    # clean OSError (HDF5's own failing writes print tracebacks from its finalisers)
    image = io.BytesIO()
    with h5py.File(image, "w") as fh:
        for key, value in data.items():
            value = np.asarray(value)
            dataset = fh.create_dataset(key, data=value,
                                        compression="gzip" if value.size > 4096 else None)
            dataset.attrs["units"] = (units or {}).get(key) or unit_of(key)
            if key in descriptions:
                dataset.attrs["description"] = descriptions[key]
        fh.attrs["bladder4d_version"] = __version__
        fh.attrs["format_version"] = FORMAT_VERSION
        fh.attrs["stage"] = stage
        fh.attrs["command"] = " ".join(["bladder4d", *sys.argv[1:]])
        fh.attrs["config"] = _canonical(config or {})
        fh.attrs["source"] = json.dumps([str(Path(s).resolve()) for s in sources])
        fh.attrs["source_sha256"] = digests
        fh.attrs["created"] = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")
        for key, value in attrs.items():
            fh.attrs[key] = json.dumps(value) if isinstance(value, (dict, list)) else value
    with atomic_path(path) as tmp, open(tmp, "wb") as out:
        out.write(image.getbuffer())
    return path


def read_stage(path: str | Path, stage: str | tuple[str, ...]) -> StageFile:
    """Read a stage file, refusing a missing file, a non-HDF5 file, another stage or format."""
    path = Path(path)
    wanted = (stage,) if isinstance(stage, str) else stage
    if not path.is_file():
        raise BadInput(f"{path}: file not found")
    try:
        with h5py.File(path, "r") as fh:
            attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in fh.attrs.items()}
            found = attrs.get("stage")
            if found not in wanted:
                what = f"a '{found}' file" if found else "not a bladder4d stage file"
                expected = " or ".join(f"'{w}'" for w in wanted)
                raise BadInput(f"{path}: {what}; expected a {expected} file")
            version = int(attrs.get("format_version", -1))
            if version != FORMAT_VERSION:
                raise BadInput(
                    f"{path}: format version {version}, this bladder4d reads {FORMAT_VERSION}"
                )
            data: dict[str, np.ndarray] = {}
            units: dict[str, str] = {}
            descriptions: dict[str, str] = {}

            def visit(name, obj):
                if isinstance(obj, h5py.Dataset):
                    data[name] = obj[()]
                    for store, key in ((units, "units"), (descriptions, "description")):
                        if key in obj.attrs:
                            value = obj.attrs[key]
                            store[name] = value.decode() if isinstance(value, bytes) else value

            fh.visititems(visit)
    except OSError as exc:
        raise BadInput(f"{path}: not a readable HDF5 file ({exc})") from None
    return StageFile(path, found, data, attrs, units, descriptions)


def _canonical(config: dict) -> str:
    """The parameter set as JSON with sorted keys: stored in a stage file, and compared with
    a later run's to tell whether the file is that run's work."""
    return json.dumps(config, sort_keys=True)


def inputs_differ(made: StageFile, config: dict, sources: list[Path]) -> str | None:
    """Why the stage file ``made`` is not the work of this config on these inputs (their
    content hashes), in a few words; None when it is."""
    if made.attrs.get("config") != _canonical(config):
        return "a run with other parameters"
    if made.attrs.get("source_sha256") != json.dumps([sha256(s) for s in sources]):
        return "another input (its content differs)"
    return None


def same_inputs(path: str | Path, stage: str, config: dict, sources: list[Path]) -> bool:
    """True when ``path`` is a ``stage`` file made from these inputs with this config."""
    try:
        existing = read_stage(path, stage)
    except BadInput:
        return False
    return inputs_differ(existing, config, sources) is None
