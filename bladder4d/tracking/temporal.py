"""Tracked trajectories smoothed over time, as much as the trajectories themselves ask for.

Each frame is registered on its own, so that each carries an error of its own: where the
slices fall on the organ, the segmentation's noise at that frame. An organ's motion is smooth
from frame to frame where the frames resolve it, and those errors are not. Every vertex
coordinate is smoothed along time by a penalised least-squares (Whittaker) smoother, whose
strength is chosen by generalised cross-validation on the trajectories themselves: strong
where the frames jitter about a smooth motion, none where the motion is as rough as the
jitter; and held down where it would move the vertices across the surface by more than the
frames' contours allow (a motion faster than cross-validation can tell from jitter). Frames
known exactly are held where they are: the reference frame and every frame that its
registration matched to round-off (a frame equal to the reference comes back to rest
exactly).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse.linalg import splu

# the strengths tried by the cross-validation (lambda, in frames^(2 order)); at order 3 a
# motion of period P frames keeps 1 / (1 + lambda (2 sin(pi / P))^6) of itself: 0.01 halves
# none (even at two frames a cycle 0.6 is kept), 1e5 halves all faster than 43 frames a cycle
STRENGTHS = np.logspace(-2, 5, 57)
# the cross-validation's strength is chosen on at most this many frames (an eigendecomposition
# of that size); longer sequences are then smoothed at that strength by a banded solve
MAX_SELECTION_FRAMES = 1500


@dataclass
class Smoothed:
    """Trajectories smoothed over time (:func:`smooth_over_time`)."""

    trajectories: np.ndarray  # (T, N, 3) mm
    strength: float           # lambda of the smoother (0: none)
    dof: float                # effective free frames, the trace of the smoother's hat matrix
                              # (NaN above MAX_SELECTION_FRAMES frames: not computed)
    shift_mm: np.ndarray      # (T,) mean displacement of each frame's vertices by the smoothing


def difference_matrix(times: np.ndarray, order: int) -> sparse.csr_matrix:
    """(T - order, T) divided differences of ``order`` on the (increasing) frame numbers
    ``times``, scaled to equal the plain differences on consecutive frames (a frame left out
    is a gap of two, not one)."""
    times = np.asarray(times, dtype=np.float64)
    d = sparse.identity(len(times), format="csr")
    for k in range(1, order + 1):
        step = sparse.diags(k / (times[k:] - times[:-k]))
        d = step @ (d[1:] - d[:-1])
    return d.tocsr()


def smooth_over_time(trajectories: np.ndarray, *, times: np.ndarray | None = None,
                     held: np.ndarray | None = None, order: int = 3,
                     strength: float | None = None, normals: np.ndarray | None = None,
                     across_limit_mm: float | None = None) -> Smoothed:
    """Smooth each vertex coordinate of ``trajectories`` (T, N, 3) mm along time.

    Minimises sum_t |x_t - y_t|^2 + lambda |D x|^2 over the frames not ``held`` ((T,) bool;
    those keep their positions, the first frame always), D the ``order``-th divided
    difference over the frame numbers ``times`` (default 0..T-1; counted in their median
    step). An ``order`` of 3 keeps a quadratic through every window, so that the peak of a
    motion is not flattened.

    ``strength`` fixes lambda; None chooses it by generalised cross-validation over
    :data:`STRENGTHS`, pooled over all coordinates, GCV(lambda) = RSS / (n (1 - tr H / n)^2)
    (none where the weakest is best). Cross-validation cannot tell a motion faster than a few
    frames a cycle from jitter; with ``normals`` (T, N, 3), the surface's unit normals at the
    vertices, and ``across_limit_mm``, the strength is then lowered along :data:`STRENGTHS`
    until the smoothing moves the vertices across the surface by at most that on average
    (where the frames' contours put them: jitter moves them mostly along it). Fewer free
    frames than ``order`` + 2: returned as they are.
    """
    y = np.asarray(trajectories, dtype=np.float64)
    n_frames = len(y)
    times = np.arange(n_frames) if times is None else np.asarray(times, dtype=np.float64)
    keep = np.zeros(n_frames, dtype=bool) if held is None else np.asarray(held, dtype=bool)
    keep = keep.copy()
    keep[0] = True
    free = ~keep
    unchanged = Smoothed(y.copy(), 0.0, float(free.sum()), np.zeros(n_frames))
    if free.sum() < order + 2:
        return unchanged
    flat = y.reshape(n_frames, -1)
    # in steps of the usual spacing: frames taken every S frames are consecutive here, a frame
    # left out among them a gap of two
    d = difference_matrix(times / np.median(np.diff(times)), order)
    smoothed, eigenvalues = None, None
    if strength is None:
        strength, eigenvalues = _cross_validated(flat, d, keep)
        if strength > 0 and normals is not None and across_limit_mm is not None:
            for lam in STRENGTHS[STRENGTHS <= strength][::-1]:
                smoothed = _solved(flat, d, keep, lam).reshape(y.shape)
                across = np.abs(((smoothed - y) * normals).sum(-1)).mean()
                if across <= across_limit_mm:
                    strength = float(lam)
                    break
            else:
                return unchanged
    if strength <= 0:
        return unchanged
    if smoothed is None:
        smoothed = _solved(flat, d, keep, strength).reshape(y.shape)
    if n_frames > MAX_SELECTION_FRAMES:  # the cross-validation saw the first frames only
        dof = float("nan")
    else:  # the cross-validation's eigenvalues are those of every frame's penalty here
        if eigenvalues is None:
            eigenvalues = _penalty_eigenvalues(d[:, free].toarray())
        dof = float((1.0 / (1.0 + strength * eigenvalues)).sum())
    shift = np.linalg.norm(smoothed - y, axis=-1).mean(1)
    return Smoothed(smoothed, float(strength), dof, shift)


def _solved(flat: np.ndarray, d: sparse.csr_matrix, keep: np.ndarray,
            strength: float) -> np.ndarray:
    """The smoothed (T, M): the free frames' normal equations
    (I + lambda Df^T Df) x_f = y_f - lambda Df^T Dh y_h, a banded solve."""
    free = ~keep
    df, dh = d[:, free], d[:, keep]
    system = (sparse.identity(int(free.sum())) + strength * (df.T @ df)).tocsc()
    rhs = flat[free] - strength * (df.T @ (dh @ flat[keep]))
    out = flat.copy()
    out[free] = splu(system).solve(rhs)
    return out


def _cross_validated(flat: np.ndarray, d: sparse.csr_matrix,
                     keep: np.ndarray) -> tuple[float, np.ndarray]:
    """The lambda of :data:`STRENGTHS` of least GCV on the first
    :data:`MAX_SELECTION_FRAMES` frames (T, M), with the frames ``keep`` held (0, none, where
    the weakest is best), and the eigenvalues of those frames' penalty Df^T Df."""
    n = min(len(flat), MAX_SELECTION_FRAMES)
    rows = d.shape[0] - (len(flat) - n)  # the differences within those frames
    d, flat, keep = d[:rows, :n].toarray(), flat[:n], keep[:n]
    free = ~keep
    df, dh = d[:, free], d[:, keep]
    offset = -(df.T @ (dh @ flat[keep]))  # the held frames' pull on the free ones
    eigenvalues, vectors = np.linalg.eigh(df.T @ df)
    eigenvalues = np.clip(eigenvalues, 0.0, None)
    z, c = vectors.T @ flat[free], vectors.T @ offset
    n_free, columns = int(free.sum()), flat.shape[1]
    best, chosen = np.inf, 0.0
    for lam in STRENGTHS:
        gain = 1.0 / (1.0 + lam * eigenvalues)
        residual = (lam * eigenvalues * gain)[:, None] * z - (lam * gain)[:, None] * c
        rss = float(np.square(residual).sum()) / (columns * n_free)
        score = rss / (1.0 - gain.sum() / n_free) ** 2
        if score < best:
            best, chosen = score, float(lam)
    # the weakest strength best: the trajectories ask for none (as rough as their jitter)
    return (0.0 if chosen == STRENGTHS[0] else chosen), eigenvalues


def _penalty_eigenvalues(df: np.ndarray) -> np.ndarray:
    """The eigenvalues of Df^T Df (clipped at 0), from which the smoother's effective number
    of free frames is tr (I + lambda Df^T Df)^-1 = sum 1 / (1 + lambda e)."""
    return np.clip(np.linalg.eigvalsh(df.T @ df), 0.0, None)
