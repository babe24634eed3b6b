"""What a tracking error does to the results, where the true motion is known (a phantom).

The vertex error alone does not say how far the strain, the area ratio or a feature map read
at the tracked vertices are from their values at the true ones: an error along the surface
moves a vertex to other material with little change of f, but stretches the mesh's edges.
These functions compare each per-vertex result of the tracked vertices with the same result of
the true vertices, frame by frame.
"""

from __future__ import annotations

import numpy as np

from bladder4d.analysis.correlation import pearson_over_time
from bladder4d.features.strain import strain
from bladder4d.mesh.quadmesh import QuadMesh, vertex_normals


def affine_start_positions(affines: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(T, N, 3) mm: the first frame's ``points`` (N, 3) mm moved by each frame's affine
    start ``affines`` (T, 4, 4), world mm to world mm, as an anchored track stores them:
    where the affine start alone would put the vertices."""
    return np.einsum("tij,nj->tni", affines[:, :3, :3], points) + affines[:, None, :3, 3]


def strain_errors(faces: np.ndarray, tracked: np.ndarray,
                  true: np.ndarray) -> dict[str, np.ndarray]:
    """Per frame (T,): the Green-Lagrange strain and the area ratio of the ``tracked`` vertices
    (T, N, 3) mm against those of the ``true`` ones (T, N, 3) mm, both relative to frame 0 of
    ``tracked`` (the mesh; frame 0 of ``true`` is the same points) on the quads ``faces``.

    Returns ``strain_error`` (the mean over vertices of |E - E*|), ``strain_true`` (mean |E*|),
    ``area_ratio_error`` (mean |A - A*|) and ``area_change_true`` (mean |A* - 1|).
    """
    mesh = QuadMesh(np.asarray(tracked[0], dtype=np.float64), np.asarray(faces))
    rows = []
    for now, truth in zip(tracked, true, strict=True):
        got, want = strain(mesh, now), strain(mesh, truth)
        rows.append((np.abs(got["strain"] - want["strain"]).mean(),
                     np.abs(want["strain"]).mean(),
                     np.abs(got["area_ratio"] - want["area_ratio"]).mean(),
                     np.abs(want["area_ratio"] - 1).mean()))
    columns = np.array(rows, dtype=np.float64).T
    return dict(zip(("strain_error", "strain_true", "area_ratio_error", "area_change_true"),
                    columns, strict=True))


def across_and_along(faces: np.ndarray, tracked: np.ndarray,
                     true: np.ndarray) -> dict[str, np.ndarray]:
    """Per frame (T,): the vertex error split across the true surface and along it, mm.

    ``vertex_error_across`` is the mean |e . n|, ``vertex_error_along`` the mean |e - (e . n) n|,
    for the errors e of the ``tracked`` vertices (T, N, 3) mm against the ``true`` ones (T, N,
    3) mm and n the unit normals of the true vertices on the quads ``faces``. A mask shows
    where its surface is: the part across it is what the contours left unfitted; the part along
    it is where the deformation's prior put each point of the surface, which no contour shows.
    """
    tracked, true = np.asarray(tracked, dtype=np.float64), np.asarray(true, dtype=np.float64)
    across, along = [], []
    for now, truth in zip(tracked, true, strict=True):
        error, unit = now - truth, vertex_normals(truth, faces)
        normal = (error * unit).sum(1)
        across.append(np.abs(normal).mean())
        along.append(np.linalg.norm(error - normal[:, None] * unit, axis=1).mean())
    return {"vertex_error_across": np.array(across), "vertex_error_along": np.array(along)}


def map_errors(tracked: np.ndarray, true: np.ndarray,
               reference: int = 0) -> dict[str, np.ndarray]:
    """Per frame (T,) for a per-vertex map (a feature) read at the tracked vertices,
    ``tracked`` (T, N), and at the true ones, ``true`` (T, N):

    ``error`` (mean |m - m*| / |m*|), ``change_true`` (mean |m*_t - m*_ref| / |m*_ref|: the
    change the tracking is to show) and the Pearson r with frame ``reference``, as
    ``correlate`` reports it, of both: ``correlation_tracked`` and ``correlation_true``.
    """
    tracked, true = np.asarray(tracked, dtype=np.float64), np.asarray(true, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        error = (np.abs(tracked - true) / np.abs(true)).mean(1)
        change = (np.abs(true - true[reference]) / np.abs(true[reference])).mean(1)
    return {"error": error, "change_true": change,
            "correlation_tracked": pearson_over_time(tracked, reference),
            "correlation_true": pearson_over_time(true, reference)}


# a true change below this (a strain, an area ratio's or a map's relative change) is a rigid
# motion's round-off: no change to be relative to
NO_CHANGE = 1e-9


def relative(error: np.ndarray, true: np.ndarray) -> float | None:
    """sum(error) / sum(true) over the frames; None where the truth does not change (a rigid
    motion: the mean true change below :data:`NO_CHANGE`), which has nothing to share."""
    true = np.asarray(true, dtype=np.float64)
    total = float(np.sum(true))
    return float(np.sum(error)) / total if total > NO_CHANGE * max(len(true), 1) else None
