"""Covariance features of k-nearest-neighbour point sets (the paper's related-work baselines).

Conventions: the neighbourhood of a point is the k nearest points of the frame *including the
point itself*; the covariance is (1/k) sum (p - mean)(p - mean)^T; eigenvalues
lambda1 <= lambda2 <= lambda3 as in the paper. Features (dimensionless except omnivariance, mm^2):
anisotropy (l3-l1)/l3, omnivariance (l1 l2 l3)^(1/3), linearity (l3-l2)/l3,
planarity (l2-l1)/l3, sphericity l1/l3, curvature (change of curvature) l1/(l1+l2+l3).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

NAMES = ("anisotropy", "omnivariance", "linearity", "planarity", "sphericity", "curvature")


def covariance_eigenvalues(points: np.ndarray, k: int = 4) -> np.ndarray:
    """(N, 3) ascending eigenvalues (mm^2) of each point's k-neighbourhood covariance."""
    points = np.asarray(points, dtype=np.float64)
    k = min(k, len(points))
    _, idx = cKDTree(points).query(points, k=k)
    nb = points[idx.reshape(len(points), k)]           # (N, k, 3)
    centred = nb - nb.mean(1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", centred, centred) / k
    return np.clip(np.linalg.eigvalsh(cov), 0.0, None)


def covariance_features(points: np.ndarray, k: int = 4) -> dict[str, np.ndarray]:
    """The six features, each (N,), for points (N, 3) in mm."""
    lam = covariance_eigenvalues(points, k)
    l1, l2, l3 = lam[:, 0], lam[:, 1], lam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return {
            "anisotropy": (l3 - l1) / l3,
            "omnivariance": np.cbrt(l1 * l2 * l3),
            "linearity": (l3 - l2) / l3,
            "planarity": (l2 - l1) / l3,
            "sphericity": l1 / l3,
            "curvature": l1 / (l1 + l2 + l3),
        }
