"""The upwind length equations of Yezzi & Prince (2003) on a voxel grid.

L0 (from the inner boundary) and L1 (from the outer one) satisfy sum_d w_d (L - L[nbr_d]) = 1
with the upwind neighbour nbr_d of each axis on the side h comes from and weights
w_d = |T_d| / dx_d (T = grad h / |grad h|). A neighbour counts only if it is strictly upwind,
so in increasing (L0) or decreasing (L1) order of h the system is triangular: one pass in that
order solves it exactly (:func:`ordered_solve`), which is what upwind relaxation sweeps
(:func:`relax`, kept as the iterative reference) converge to after as many sweeps as the
longest upwind chain. Grids are (X, Y, Z); lengths in mm.
"""

from __future__ import annotations

import numba
import numpy as np
import torch


def _compiled(function):
    """numba-compile ``function``, cached on disk where numba finds a writable place (beside
    the package or in the user's cache); without one (a read-only install and home, as on
    some clusters), compiled afresh in each process (~1 s) instead of failing."""
    try:
        return numba.njit(cache=True, nogil=True)(function)
    except RuntimeError:  # numba: "cannot cache function ...: no locator available"
        return numba.njit(nogil=True)(function)


def upwind_table(h: np.ndarray, region: np.ndarray, spacing, lower: bool, real=np.float64):
    """The upwind system of L0 (``lower``) or L1 on the voxels of ``region``, in raster order.

    Returns (flat, nbrs, wts): the voxels' flat indices, their three upwind neighbours (3, n)
    (the lower-h side for L0, the higher-h side for L1) and the weights |T_d| / dx_d (3, n)
    with T = grad h / |grad h| (central differences). A neighbour that is not strictly upwind
    gets weight 0 (it cannot inform the voxel), which makes the system causal: triangular in
    increasing (L0) or decreasing (L1) order of h. ``region`` must not touch the grid's faces.
    Indices are int32 where the grid allows.
    """
    index = np.int32 if h.size < 2**31 else np.int64
    flat = np.flatnonzero(region).astype(index, copy=False)  # raster (C) order of the grid
    nbrs = np.empty((3, len(flat)), dtype=index)
    wts = np.empty((3, len(flat)), dtype=real)
    # steps of the C-ordered flat index, whatever the memory layout of h
    strides = np.array([h.shape[1] * h.shape[2], h.shape[2], 1], dtype=index)
    _fill_table(np.ascontiguousarray(h).ravel(), flat, strides,
                np.asarray(spacing, dtype=np.float64), lower, nbrs, wts)
    return flat, nbrs, wts


@_compiled
def _fill_table(h, flat, strides, spacing, lower, nbrs, wts):  # pragma: no cover (compiled)
    # one pass over the voxels (an array version needs ~20 full-size temporaries: 5x slower)
    for i in range(len(flat)):
        v = flat[i]
        here = h[v]
        norm = 0.0
        for d in range(3):
            plus, minus = h[v + strides[d]], h[v - strides[d]]
            grad = abs(plus - minus) / (2 * spacing[d])
            norm += grad * grad
            if lower:
                pick_minus = minus < plus
                upwind = min(minus, plus) < here
            else:
                pick_minus = minus > plus
                upwind = max(minus, plus) > here
            nbrs[d, i] = v - strides[d] if pick_minus else v + strides[d]
            wts[d, i] = grad if upwind else 0.0
        scale = 1 / (np.sqrt(norm) + 1e-30)
        for d in range(3):
            wts[d, i] *= scale / spacing[d]


def ordered_solve(values: np.ndarray, h: np.ndarray, flat, nbrs, wts, lower: bool,
                  order: np.ndarray | None = None):
    """Solve the equations of :func:`upwind_table`'s voxels exactly, in upwind order of h
    (increasing for L0 = ``lower``, decreasing for L1): Yezzi & Prince's ordered traversal.
    ``values`` (X, Y, Z) holds the known lengths off ``flat`` (the boundaries); returns a copy
    with ``flat`` solved. A voxel with no upwind neighbour (a local extremum of h) gets 0.
    ``order``: the increasing-h order of ``flat`` (an argsort of h there) when known
    (:func:`sub_order`); voxels of equal h may come in any order, since an upwind neighbour
    has a strictly lower (L0) or higher (L1) h.
    """
    out = values.ravel().copy()
    if order is None:
        order = increasing_order(h.ravel()[flat])
    _forward_substitution(out, flat, nbrs, wts, order if lower else order[::-1])
    return out.reshape(values.shape)


def increasing_order(values: np.ndarray) -> np.ndarray:
    """Indices that put the 1D ``values`` in increasing order (ties in any order), as
    ``np.argsort``. float32 values are sorted by their bits, in two stable radix passes of 16
    bits (numpy's radix sort of uint16): 3x faster than a comparison sort at the million
    voxels of a shell; other dtypes by ``np.argsort``."""
    if values.dtype != np.float32:
        return np.argsort(values)
    bits = values.view(np.uint32)
    # IEEE floats order as their bits once negatives have all bits flipped and the sign bit
    # of the others is set
    key = bits ^ np.where(bits >> 31, np.uint32(0xFFFFFFFF), np.uint32(0x80000000))
    order = np.argsort((key & 0xFFFF).astype(np.uint16), kind="stable")
    return order[np.argsort((key[order] >> 16).astype(np.uint16), kind="stable")]


def sub_order(order: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """The increasing-h order of a subset of a region's voxels, from the region's own
    (``order``, an argsort of h over its raster-ordered voxels) and ``inside`` (bool, one per
    region voxel, raster order): both voxel lists are in raster order, so a region voxel's
    place in the subset is the count of subset voxels before it. One sort serves L0's region
    and L1's larger one (the sort is most of the ordered solve's time)."""
    place = np.cumsum(inside) - 1
    return place[order[inside[order]]]


@_compiled
def _forward_substitution(out, flat, nbrs, wts, order):  # pragma: no cover (compiled)
    # sequential by nature: each voxel needs its upwind neighbours first, so a compiled loop
    # (one pass, ~30 ns a voxel) instead of array operations
    for i in order:
        w0, w1, w2 = wts[0, i], wts[1, i], wts[2, i]
        total = w0 + w1 + w2
        if total > 0:
            out[flat[i]] = (1 + w0 * out[nbrs[0, i]] + w1 * out[nbrs[1, i]]
                            + w2 * out[nbrs[2, i]]) / total
        else:
            out[flat[i]] = 0


def relax(values: np.ndarray, flat, nbrs, wts, tol: float, max_iter: int,
           device: str = "cpu"):
    """The same equations by upwind relaxation (Jacobi sweeps as torch gathers) until the max
    change is below ``tol`` mm: the iterative reference of :func:`ordered_solve`."""
    L = torch.from_numpy(values.ravel().copy()).to(device)
    flat_t, nb, w = (torch.from_numpy(a).to(device) for a in (flat, nbrs, wts))
    wsum = w.sum(0)
    stuck = wsum <= 0
    wsum = torch.where(stuck, torch.ones_like(wsum), wsum)
    sweeps, change = 0, float("inf")
    while sweeps < max_iter:
        new = torch.where(stuck, torch.zeros_like(wsum), (1 + (w * L[nb]).sum(0)) / wsum)
        change = float((new - L[flat_t]).abs().max()) if len(flat) else 0.0
        L[flat_t] = new
        sweeps += 1
        if change < tol:
            break
    return L.cpu().numpy().reshape(values.shape), sweeps, change
