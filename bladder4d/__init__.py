"""bladder4d: track a soft organ through a 4D segmentation and characterise its deformation.

Method: Makki et al., "A new geodesic-based feature for characterization of 3D shapes",
ICPR 2020. Stages: mesh -> track -> feature -> correlate, each reading and writing HDF5.
"""

__version__ = "0.1.0"
FORMAT_VERSION = 1

_API = ("correlate", "geodesic_feature", "mesh_mask", "track")
__all__ = [*_API, "__version__"]


def __getattr__(name: str):
    """The array API (bladder4d.api), imported on first use: the command line starts fast."""
    if name in _API:
        from bladder4d import api

        return getattr(api, name)
    raise AttributeError(f"module 'bladder4d' has no attribute {name!r}")
