"""Per-vertex shape features: the geodesic feature, covariance baselines, strain."""

from bladder4d.features.covariance import NAMES as COVARIANCE_NAMES
from bladder4d.features.covariance import covariance_features
from bladder4d.features.geodesic import geodesic_field, principal_axis_length, working_voxel
from bladder4d.features.strain import strain

__all__ = ["COVARIANCE_NAMES", "covariance_features", "geodesic_field",
           "principal_axis_length", "strain", "working_voxel"]
