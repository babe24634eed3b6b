"""bladder4d: track a soft organ through a 4D segmentation and characterise its deformation.

Method: Makki et al., "A new geodesic-based feature for characterization of 3D shapes",
ICPR 2020. Stages: mesh -> track -> feature -> correlate, each reading and writing HDF5.
"""

__version__ = "0.1.0"
FORMAT_VERSION = 1
