"""Files at the edges: NIfTI sequences, HDF5 stage files, mesh exports."""

from bladder4d.io.atomic import atomic_path
from bladder4d.io.nifti import Sequence, apply_affine, open_sequence, voxel_sizes
from bladder4d.io.stagefile import read_stage, write_stage

__all__ = [
    "Sequence",
    "apply_affine",
    "atomic_path",
    "open_sequence",
    "read_stage",
    "voxel_sizes",
    "write_stage",
]
