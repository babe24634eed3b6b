"""The geodesic shape feature f = R / G (Makki et al. 2020) of a binary mask.

Between S_in (the mask eroded by 1 mm, h = 0) and the outside of the sphere of radius
R = radius_factor * l around the mask's centroid (h = outer_value), with l = 2 sqrt(5 lambda_max)
the major-axis length of the solid ellipsoid with the mask's second moments, solve Laplace for
h; T = grad h / |grad h|; solve grad L0 . T = 1 from S_in and -grad L1 . T = 1 from the sphere
with upwind differences (Yezzi & Prince 2003); G = L0 + L1.

Erosion: by default Euclidean (the voxels deeper than 1 mm below the mask surface, which at
1 mm voxels is the depth of the paper's one-voxel cross, with sub-voxel start values); the
paper's cross is ``erosion = "cross"``. L0 starts at minus each S_in voxel's depth below the
inner surface and L1 is exact outside the sphere (R - |x - c| <= 0), so neither boundary adds
a staircase bias. In upwind order the L0/L1 equations are triangular: they are solved exactly
by one sparse triangular solve (the ordered traversal), or by relaxation sweeps
(``length_solver = "relaxation"``, the same fixed point). Anisotropic voxels use the
anisotropic stencil (no resampling). Distances are in mm.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
import torch
from scipy import ndimage, sparse
from scipy.sparse.linalg import spsolve_triangular
from scipy.spatial import cKDTree

from bladder4d.errors import BadInput
from bladder4d.features.laplace import multigrid_size, solve_laplace
from bladder4d.io.nifti import voxel_sizes
from bladder4d.mesh.surface import bounding_box, largest_component

log = logging.getLogger("bladder4d")


@dataclass
class GeodesicField:
    """Fields on the working grid (X, Y, Z) in mm and how to map world points onto it."""

    thickness: np.ndarray    # G = L0 + L1, mm; NaN where undefined (off the shell and rim)
    l0: np.ndarray
    l1: np.ndarray
    radius: float            # R, mm
    centre: np.ndarray       # (3,) world mm
    to_grid: np.ndarray      # (4, 4) world mm -> working-grid voxel index
    diagnostics: dict
    h: np.ndarray            # the Laplace solution (float32): the next frame's initial guess
    origin: np.ndarray       # (3,) int: image voxel index of the working grid's [0, 0, 0]

    def sample(self, points: np.ndarray) -> dict[str, np.ndarray]:
        """Trilinear samples of f, G, L0, L1 at world points (N, 3).

        G is defined on the shell and the rim of S_in only: each point averages the defined
        corners of its cell (weights renormalised); a point with none takes the nearest
        defined voxel.
        """
        idx = (np.asarray(points, dtype=np.float64) @ self.to_grid[:3, :3].T
               + self.to_grid[:3, 3]).T
        get = lambda a: ndimage.map_coordinates(a, idx, order=1, mode="nearest")  # noqa: E731
        defined = np.isfinite(self.thickness)
        weight = get(defined.astype(np.float64))
        g = get(np.where(defined, self.thickness, 0.0)) / np.where(weight > 0, weight, 1.0)
        lost = weight <= 1e-9
        if lost.any():
            cells = np.argwhere(defined)
            _, nearest = cKDTree(cells).query(idx[:, lost].T)
            g[lost] = self.thickness[tuple(cells[nearest].T)]
        return {"geodesic": self.radius / g, "thickness": g, "l0": get(self.l0),
                "l1": get(self.l1)}


def principal_axis_length(mask: np.ndarray, affine: np.ndarray) -> tuple[float, np.ndarray]:
    """(l, centroid): l = 2 sqrt(5 lambda_max) mm from a PCA of the voxel centres in world mm.

    The index-space moments come from the mask's projections (sums over one or two axes), so
    no coordinate list is built; world = A index + b maps them exactly.
    """
    m = mask.astype(np.float64)
    total = m.sum()
    axes = [np.arange(n, dtype=np.float64) for n in mask.shape]
    mean = np.array([(m.sum(axis=tuple(a for a in range(3) if a != d)) * axes[d]).sum()
                     for d in range(3)]) / total
    cov = np.empty((3, 3))
    for i in range(3):
        for j in range(i, 3):
            if i == j:
                proj = m.sum(axis=tuple(a for a in range(3) if a != i))
                second = (proj * axes[i] ** 2).sum()
            else:
                proj = m.sum(axis=3 - i - j)                  # over the third axis: (i, j)
                second = axes[i] @ proj @ axes[j]
            cov[i, j] = cov[j, i] = second / total - mean[i] * mean[j]
    linear = affine[:3, :3]
    world_cov = linear @ cov @ linear.T
    centroid = linear @ mean + affine[:3, 3]
    return 2.0 * np.sqrt(5.0 * np.linalg.eigvalsh(world_cov)[-1]), centroid


def _upwind_table(h: np.ndarray, region: np.ndarray, spacing, lower: bool, real=np.float64):
    """The upwind system of L0 (``lower``) or L1 on the voxels of ``region``, in raster order.

    Returns (flat, nbrs, wts): the voxels' flat indices, their three upwind neighbours (3, n)
    (the lower-h side for L0, the higher-h side for L1) and the weights |T_d| / dx_d (3, n)
    with T = grad h / |grad h| (central differences). A neighbour that is not strictly upwind
    gets weight 0 (it cannot inform the voxel), which makes the system causal: triangular in
    increasing (L0) or decreasing (L1) order of h. Raster order keeps the neighbour reads
    close in memory (they are the costly part); indices are int32 where the grid allows.
    """
    hf = h.ravel()
    index = np.int32 if h.size < 2**31 else np.int64
    flat = np.flatnonzero(region).astype(index, copy=False)
    here = hf[flat]
    strides = np.array(h.strides) // h.itemsize
    nbrs = np.empty((3, len(flat)), dtype=index)
    wts = np.empty((3, len(flat)), dtype=real)
    norm = np.zeros(len(flat), dtype=real)
    for d in range(3):
        h_plus, h_minus = hf[flat + strides[d]], hf[flat - strides[d]]
        np.subtract(h_plus, h_minus, out=wts[d])
        np.abs(wts[d], out=wts[d])
        wts[d] *= 1 / (2 * spacing[d])
        norm += wts[d] ** 2
        pick_minus = h_minus < h_plus if lower else h_minus > h_plus
        nbrs[d] = flat + np.where(pick_minus, -strides[d], strides[d]).astype(index)
        upwind = (np.minimum(h_minus, h_plus) < here if lower
                  else np.maximum(h_minus, h_plus) > here)
        wts[d] *= upwind                    # not strictly upwind: no information
    norm = 1 / (np.sqrt(norm) + 1e-30)
    for d in range(3):
        wts[d] *= norm / spacing[d]
    return flat, nbrs, wts


def _ordered_solve(values: np.ndarray, h: np.ndarray, flat, nbrs, wts, lower: bool):
    """Solve sum_d w_d (L - L[nbr_d]) = 1 on ``flat`` voxels exactly: in increasing (``lower``)
    or decreasing order of h the system is lower triangular, so one sparse triangular solve
    gives what upwind relaxation sweeps converge to (Yezzi & Prince 2003's ordered traversal).
    Other voxels keep ``values``.
    """
    n = len(flat)
    out = values.ravel().copy()
    if n == 0:
        return out.reshape(values.shape)
    index = nbrs.dtype
    order = np.argsort(h.ravel()[flat])
    if not lower:
        order = order[::-1]
    rank = np.empty(n, dtype=index)            # raster row -> its row in upwind order
    rank[order] = np.arange(n, dtype=index)
    position = np.full(values.size, -1, dtype=index)
    position[flat] = rank
    wsum = wts.sum(0)
    stuck = wsum <= 0                          # no upwind neighbour: a local extremum of h
    scale = (1 / np.where(stuck, 1, wsum)).astype(wts.dtype)   # rows scaled to a unit diagonal
    # per row, in raster order: the three links (a known neighbour, outside ``flat``, moves to
    # the right-hand side; a missing link points at the row itself with weight 0 and is
    # merged into the unit diagonal by sum_duplicates), then the diagonal
    cols = np.empty((n, 4), dtype=index)
    vals = np.empty((n, 4), dtype=wts.dtype)
    known = np.zeros(n, dtype=wts.dtype)
    for d in range(3):
        col = position[nbrs[d]]
        link = (col >= 0) & (wts[d] > 0)
        known += np.where(col < 0, wts[d] * out[nbrs[d]], 0)
        cols[:, d] = np.where(link, col, rank)
        vals[:, d] = np.where(link, -wts[d] * scale, 0)
    del position
    cols[:, 3] = rank
    vals[:, 3] = 1
    rhs = np.where(stuck, 0, (1 + known) * scale).astype(wts.dtype)
    del known
    # rows into upwind order (np.take on axis 0 copies whole rows: ~8x faster than cols[order])
    cols, vals, rhs = (np.take(a, order, axis=0) for a in (cols, vals, rhs))
    matrix = sparse.csr_matrix((vals.ravel(), cols.ravel(),
                                np.arange(0, 4 * n + 1, 4, dtype=np.int64)), shape=(n, n))
    del cols, vals
    matrix.sum_duplicates()
    solution = spsolve_triangular(matrix, rhs, lower=True, unit_diagonal=True,
                                  overwrite_A=True, overwrite_b=True)
    out[flat[order]] = solution
    return out.reshape(values.shape)


def _relax(values: np.ndarray, flat, nbrs, wts, tol: float, max_iter: int,
           device: str = "cpu"):
    """The same equations by upwind relaxation (Jacobi sweeps as torch gathers) until the max
    change is below ``tol`` mm: the iterative reference of :func:`_ordered_solve`."""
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


def thickness_between(inner, fixed, values, guess, l0_start, l1_start, spacing, params,
                      device="cpu", near=None):
    """G = L0 + L1 (mm) on a grid (X, Y, Z) between the inner set and the other fixed voxels.

    inner (bool): S_in, h = 0; fixed (bool): S_in, the outer region and the grid's faces, with
    Dirichlet ``values``; ``guess``: initial h. L0 starts from ``l0_start`` on S_in, L1 from
    ``l1_start`` on the fixed voxels outside S_in (exact signed distances there remove the
    staircase bias). ``near`` (bool, optional): the voxels where G will be read; L0 is then
    solved only up to the highest h among them, which is exact there (L0 at a voxel depends
    on lower h only) and skips most of the shell. Returns (G, L0, L1, diagnostics); G is NaN
    where it is not computed (off the shell and its rim inside S_in, beyond ``near``'s level).
    ``diagnostics["h"]`` is the Laplace solution (popped by :func:`geodesic_field`).
    """
    dtype = torch.float64 if params["dtype"] == "float64" else torch.float32
    t = lambda a: torch.as_tensor(a, dtype=dtype, device=device)  # noqa: E731
    started = time.perf_counter()
    lap = solve_laplace(torch.as_tensor(fixed, device=device), t(values), spacing, t(guess),
                        params["laplace_tolerance"], params["max_iterations"],
                        params["laplace_solver"])
    real = np.float64 if params["dtype"] == "float64" else np.float32
    h = lap.h.cpu().numpy()
    laplace_seconds = time.perf_counter() - started
    cross = ndimage.generate_binary_structure(3, 1)
    shell = ~fixed
    l0 = np.where(inner, l0_start, 0).astype(real)
    l1 = np.where(fixed & ~inner, l1_start, 0).astype(real)
    # L1 is also needed on the inner rim so that vertices next to S_in interpolate cleanly
    box = bounding_box(inner, pad=1)
    rim = np.zeros_like(inner)
    rim[box] = inner[box] & ndimage.binary_dilation(shell[box], cross)
    l0_region = shell
    if near is not None and (near & shell).any():
        l0_region = shell & (h <= h[near & shell].max())
    diagnostics = {"laplace_iterations": lap.iterations, "laplace_residual": lap.residual,
                   "laplace_seconds": laplace_seconds, "h": h.astype(np.float32, copy=False)}
    del lap
    relax = params["length_solver"] == "relaxation"
    tol, cap = params["length_tolerance"], params["max_iterations"]
    lengths, sweeps, change = [], [], 0.0
    # one table at a time: L0 on the shell up to the surface level, L1 on the shell and rim
    for start, region, lower in ((l0, l0_region, True), (l1, shell | rim, False)):
        table = _upwind_table(h, region, spacing, lower, real)
        if relax:
            result, n_sweeps, last = _relax(start, *table, tol, cap, device)
            sweeps.append(n_sweeps)
            change = max(change, last)
        else:
            result = _ordered_solve(start, h, *table, lower)
            sweeps.append(0)
        del table
        lengths.append(result)
    l0, l1 = lengths
    diagnostics.update({"l0_sweeps": sweeps[0], "l1_sweeps": sweeps[1],
                        "length_change": change})
    thickness = np.where(l0_region | rim, l0 + l1, np.nan)
    return thickness, l0, l1, diagnostics


def _inner_boundary(work: np.ndarray, spacing: np.ndarray, length: float, params: dict,
                    name: str) -> tuple[np.ndarray, np.ndarray, float]:
    """S_in and the L0 start values on it (<= 0 mm: minus the depth below the inner surface).

    ``erosion = "euclidean"``: the voxels deeper than ``erosion_depth`` mm (or
    ``erosion_fraction`` * l when that is > 0: scale-invariant) below the mask surface, with
    sub-voxel start values. ``erosion = "cross"``: ``erosion_depth`` iterations of the
    6-connected cross (the paper), shrunk with a warning if it would leave nothing. Returns
    (inner, l0_start, depth: mm for euclidean, iterations for cross).
    """
    if params["erosion"] not in ("euclidean", "cross"):
        raise BadInput(f"feature.erosion must be euclidean or cross, got {params['erosion']!r}")
    if params["erosion"] == "euclidean":
        depth = (params["erosion_fraction"] * length if params["erosion_fraction"] > 0
                 else params["erosion_depth"])
        # depth below the mask surface, which lies half a step outside the last inside voxel
        # centres: the EDT to the nearest outside voxel centre minus half a step
        # (on the mask's bounding box plus one voxel: the EDT is the costly step)
        box = bounding_box(work)
        padded = np.pad(work[box], 1)  # background all round, even where the box is the grid
        below = np.zeros(work.shape)
        below[box] = ndimage.distance_transform_edt(padded, sampling=spacing)[1:-1, 1:-1, 1:-1]
        below -= 0.5 * float(np.min(spacing))
        inner = below > depth
        if not inner.any():
            raise BadInput(f"{name}: a {depth:.2f} mm erosion leaves nothing (shape too thin "
                           "for the feature)")
        return inner, np.where(inner, depth - below, 0.0), float(depth)
    cross = ndimage.generate_binary_structure(3, 1)
    erosion = int(round(params["erosion_depth"]))
    inner = ndimage.binary_erosion(work, cross, iterations=erosion) if erosion else work.copy()
    while not inner.any() and erosion > 1:
        erosion -= 1
        log.warning("%s: erosion emptied the mask; using %d iteration(s)", name, erosion)
        inner = ndimage.binary_erosion(work, cross, iterations=erosion)
    if not inner.any():
        raise BadInput(f"{name}: the eroded mask is empty (shape too thin for the feature)")
    # sub-voxel start values: depth of S_in voxels below the smoothed inner surface
    smooth = ndimage.gaussian_filter(inner.astype(np.float64), 1.0 / spacing)
    gsm = np.sqrt(sum(g**2 for g in np.gradient(smooth, *spacing))) + 1e-12
    return inner, -np.clip((smooth - 0.5) / gsm, 0.0, None), float(erosion)


def geodesic_field(mask: np.ndarray, affine: np.ndarray, params: dict,
                   name: str = "mask", device: str = "cpu",
                   previous: GeodesicField | None = None) -> GeodesicField:
    """Compute G, L0, L1 for a boolean mask (X, Y, Z) with a (4, 4) voxel -> world affine.

    ``previous``: the field of the previous frame of the same image grid; its Laplace solution
    is the initial guess where the working grids overlap (consecutive frames differ little,
    so CG needs fewer iterations; the converged result does not depend on it).
    """
    started = time.perf_counter()
    spacing = voxel_sizes(affine)
    if not mask.any():
        raise BadInput(f"{name}: empty mask")
    # the organ's bounding box: a large image (a label map) costs no more than the organ
    box = bounding_box(mask, pad=1)
    offset = np.array([b.start for b in box])
    solid = largest_component(mask[box], name)  # warns when it drops other components
    to_image = np.eye(4)
    to_image[:3, 3] = offset
    length, centre = principal_axis_length(solid, affine @ to_image)
    radius = params["radius_factor"] * length
    # working grid: the sphere's bounding box plus a margin, in the image's index space
    centre_idx = np.linalg.solve(affine[:3, :3], centre - affine[:3, 3])
    half = np.ceil(radius / spacing).astype(int) + params["margin"] + 1
    lo = np.floor(centre_idx).astype(int) - half
    shape = 2 * half + 1
    if params["laplace_solver"] == "multigrid":  # padded at the far side (outside the sphere)
        shape = np.array([multigrid_size(int(n)) for n in shape])
    work = np.zeros(shape, dtype=bool)
    src_lo, src_hi = np.maximum(lo, offset), np.minimum(lo + shape, offset + solid.shape)
    work[tuple(slice(a - o, b - o) for a, b, o in zip(src_lo, src_hi, lo, strict=True))] = \
        solid[tuple(slice(a - o, b - o) for a, b, o in zip(src_lo, src_hi, offset, strict=True))]

    inner, l0_start, erosion = _inner_boundary(work, spacing, length, params, name)

    # mm from the sphere's centre on the working grid (orthogonal axes), by broadcasting
    real = np.float64 if params["dtype"] == "float64" else np.float32
    axes = [((np.arange(n) + lo[d] - centre_idx[d]) * spacing[d]).astype(real)
            for d, n in enumerate(shape)]
    dist = np.sqrt(axes[0][:, None, None] ** 2 + axes[1][None, :, None] ** 2
                   + axes[2][None, None, :] ** 2)
    outside = dist >= radius
    if (inner & outside).any():
        raise BadInput(f"{name}: the inner boundary reaches the sphere (R = {radius:.1f} mm)")
    fixed = inner | outside
    fixed[[0, -1], :, :] = fixed[:, [0, -1], :] = fixed[:, :, [0, -1]] = True

    outer = float(params["outer_value"])
    values = np.where(inner, 0, outer).astype(real)
    # initial h: the harmonic profile between concentric spheres of the same volumes
    r_in = max(0.5, float(np.cbrt(inner.sum() * np.prod(spacing) * 3 / (4 * np.pi))))
    r_in = min(r_in, 0.99 * radius)
    with np.errstate(divide="ignore"):
        guess = outer * (1 / r_in - 1 / np.maximum(dist, r_in)) / (1 / r_in - 1 / radius)
    if previous is not None:
        a_lo = np.maximum(lo, previous.origin)
        a_hi = np.minimum(lo + shape, previous.origin + np.array(previous.h.shape))
        if np.all(a_hi > a_lo):
            guess[tuple(slice(a - o, b - o) for a, b, o in zip(a_lo, a_hi, lo, strict=True))] = \
                previous.h[tuple(slice(a - o, b - o) for a, b, o in
                                 zip(a_lo, a_hi, previous.origin, strict=True))]
    guess = np.clip(guess, 0.0, outer).astype(real, copy=False)
    l1_start = real(radius) - dist
    del dist
    # G is read at the organ surface: the mask's boundary band, one voxel either side
    cross = ndimage.generate_binary_structure(3, 1)
    box = bounding_box(work, pad=2)
    near = np.zeros_like(work)
    near[box] = ndimage.binary_dilation(work[box], cross) & ~ndimage.binary_erosion(work[box],
                                                                                  cross)
    thickness, l0, l1, diagnostics = thickness_between(
        inner, fixed, values, guess, l0_start, l1_start, spacing, params, device, near)
    diagnostics.update({"grid": list(map(int, shape)), "erosion": erosion,
                        "seconds": time.perf_counter() - started})
    to_grid = np.linalg.inv(affine)
    to_grid[:3, 3] -= lo
    h = diagnostics.pop("h")
    return GeodesicField(thickness, l0, l1, radius, centre, to_grid, diagnostics, h, lo)
