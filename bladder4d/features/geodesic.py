"""The geodesic shape feature f = R / G (Makki et al. 2020) of a binary mask.

Between S_in (the mask eroded with a 6-connected cross, h = 0) and the outside of the sphere of
radius R = radius_factor * l around the mask's centroid (h = outer_value), with
l = 2 sqrt(5 lambda_max) the major-axis length of the solid ellipsoid with the mask's second
moments, solve Laplace for h; T = grad h / |grad h|; solve grad L0 . T = 1 from S_in and
-grad L1 . T = 1 from the sphere by upwind relaxation (Yezzi & Prince 2003); G = L0 + L1.

Sub-voxel boundaries: L0 starts at -depth of each S_in voxel below the smoothed inner surface, and
L1 is exact outside the sphere (R - |x - c| <= 0), so neither boundary adds a staircase bias.
Anisotropic voxels use the anisotropic stencil (no resampling). Distances are in mm.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
import torch
from scipy import ndimage

from bladder4d.errors import BadInput
from bladder4d.features.laplace import solve_laplace
from bladder4d.io.nifti import voxel_sizes

log = logging.getLogger("bladder4d")


@dataclass
class GeodesicField:
    """Fields on the working grid (X, Y, Z) in mm and how to map world points onto it."""

    thickness: np.ndarray    # G = L0 + L1, mm
    l0: np.ndarray
    l1: np.ndarray
    radius: float            # R, mm
    centre: np.ndarray       # (3,) world mm
    to_grid: np.ndarray      # (4, 4) world mm -> working-grid voxel index
    diagnostics: dict

    def sample(self, points: np.ndarray) -> dict[str, np.ndarray]:
        """Trilinear samples of f, G, L0, L1 at world points (N, 3)."""
        idx = (np.asarray(points) @ self.to_grid[:3, :3].T + self.to_grid[:3, 3]).T
        get = lambda a: ndimage.map_coordinates(a, idx, order=1, mode="nearest")  # noqa: E731
        g = get(self.thickness)
        return {"geodesic": self.radius / g, "thickness": g, "l0": get(self.l0),
                "l1": get(self.l1)}


def principal_axis_length(mask: np.ndarray, affine: np.ndarray) -> tuple[float, np.ndarray]:
    """(l, centroid): l = 2 sqrt(5 lambda_max) mm from a PCA of the voxel centres in world mm."""
    ijk = np.argwhere(mask).astype(np.float64)
    world = ijk @ affine[:3, :3].T + affine[:3, 3]
    centroid = world.mean(0)
    cov = np.cov((world - centroid).T, bias=True)
    return 2.0 * np.sqrt(5.0 * np.linalg.eigvalsh(cov)[-1]), centroid


def _upwind_tables(h: np.ndarray, region: np.ndarray, spacing, lower: bool):
    """For each voxel of ``region`` (flat indices, ordered by h): its three upwind neighbours
    (on the lower-h side for L0, the higher-h side for L1) and the weights |T_d| / dx_d."""
    grad = np.stack(np.gradient(h, *spacing))
    norm = np.sqrt((grad**2).sum(0)) + 1e-30
    flat = np.flatnonzero(region)
    order = np.argsort(h.ravel()[flat], kind="stable")
    flat = flat[order] if lower else flat[order[::-1]]
    coords = np.unravel_index(flat, h.shape)
    strides = np.array(h.strides) // h.itemsize
    nbrs, wts = [], []
    hf = h.ravel()
    for d in range(3):
        plus, minus = flat + strides[d], flat - strides[d]
        pick_minus = hf[minus] < hf[plus] if lower else hf[minus] > hf[plus]
        nbrs.append(np.where(pick_minus, minus, plus))
        wts.append(np.abs(grad[d][coords]) / norm[coords] / spacing[d])
    return flat, np.stack(nbrs), np.stack(wts)


def _march(values: np.ndarray, flat, nbrs, wts, tol: float, max_iter: int, chunks: int):
    """Solve L = (1 + sum_d w_d L[nbr_d]) / sum_d w_d on ``flat`` voxels.

    One ordered pass over chunks of increasing h (upwind neighbours are mostly final by then),
    then Jacobi sweeps over all voxels until the max change is below ``tol`` (mm).
    """
    L = torch.from_numpy(values.ravel().copy())
    flat_t, nb, w = map(torch.from_numpy, (flat, nbrs, wts))
    wsum = w.sum(0).clamp_min(1e-12)
    bounds = np.linspace(0, len(flat), chunks + 1).astype(int)
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        for _ in range(2):
            L[flat_t[a:b]] = (1 + (w[:, a:b] * L[nb[:, a:b]]).sum(0)) / wsum[a:b]
    sweeps, change = 0, float("inf")
    while sweeps < max_iter:
        new = (1 + (w * L[nb]).sum(0)) / wsum
        change = float((new - L[flat_t]).abs().max()) if len(flat) else 0.0
        L[flat_t] = new
        sweeps += 1
        if change < tol:
            break
    return L.numpy().reshape(values.shape), sweeps, change


def thickness_between(inner, fixed, values, guess, l0_start, l1_start, spacing, params,
                      device="cpu"):
    """G = L0 + L1 (mm) on a grid (X, Y, Z) between the inner set and the other fixed voxels.

    inner (bool): S_in, h = 0; fixed (bool): S_in, the outer region and the grid's faces, with
    Dirichlet ``values``; ``guess``: initial h. L0 starts from ``l0_start`` on S_in, L1 from
    ``l1_start`` on the fixed voxels outside S_in (exact signed distances there remove the
    staircase bias). Returns (G, L0, L1, diagnostics); G off the shell is the nearest shell value.
    """
    dtype = torch.float64 if params["dtype"] == "float64" else torch.float32
    t = lambda a: torch.as_tensor(a, dtype=dtype, device=device)  # noqa: E731
    lap = solve_laplace(torch.as_tensor(fixed, device=device), t(values), spacing, t(guess),
                        params["laplace_tolerance"], params["max_iterations"], "cg")
    h = lap.h.double().cpu().numpy()
    cross = ndimage.generate_binary_structure(3, 1)
    shell = ~fixed
    l0 = np.where(inner, l0_start, 0.0)
    l1 = np.where(fixed & ~inner, l1_start, 0.0)
    # L1 is also needed on the inner rim so that vertices next to S_in interpolate cleanly
    rim = inner & ndimage.binary_dilation(shell, cross)
    tol, cap = params["length_tolerance"], params["max_iterations"]
    chunks = int(max(16, 2 * max(h.shape)))
    flat0, nb0, w0 = _upwind_tables(h, shell, spacing, lower=True)
    l0, sweeps0, change0 = _march(l0, flat0, nb0, w0, tol, cap, chunks)
    flat1, nb1, w1 = _upwind_tables(h, shell | rim, spacing, lower=False)
    l1, sweeps1, change1 = _march(l1, flat1, nb1, w1, tol, cap, chunks)
    thickness = l0 + l1
    # fill voxels off the shell with the nearest shell value (for interpolation at the surface)
    _, nearest = ndimage.distance_transform_edt(~(shell | rim), sampling=spacing,
                                                return_indices=True)
    thickness = thickness[tuple(nearest)]
    diagnostics = {"laplace_iterations": lap.iterations, "laplace_residual": lap.residual,
                   "l0_sweeps": sweeps0, "l1_sweeps": sweeps1,
                   "length_change": max(change0, change1)}
    return thickness, l0, l1, diagnostics


def geodesic_field(mask: np.ndarray, affine: np.ndarray, params: dict,
                   name: str = "mask", device: str = "cpu") -> GeodesicField:
    """Compute G, L0, L1 for a boolean mask (X, Y, Z) with a (4, 4) voxel -> world affine."""
    started = time.perf_counter()
    spacing = voxel_sizes(affine)
    length, centre = principal_axis_length(mask, affine)
    radius = params["radius_factor"] * length
    # working grid: the sphere's bounding box plus a margin, in the image's index space
    centre_idx = np.linalg.solve(affine[:3, :3], centre - affine[:3, 3])
    half = np.ceil(radius / spacing).astype(int) + params["margin"] + 1
    lo = np.floor(centre_idx).astype(int) - half
    shape = 2 * half + 1
    work = np.zeros(shape, dtype=bool)
    src_lo, src_hi = np.maximum(lo, 0), np.minimum(lo + shape, mask.shape)
    dst_lo = src_lo - lo
    work[tuple(slice(a, a + (b - c)) for a, b, c in zip(dst_lo, src_hi, src_lo, strict=True))] = \
        mask[tuple(slice(c, b) for c, b in zip(src_lo, src_hi, strict=True))]

    # inner boundary: erosion with the cross, shrunk if it would leave nothing
    cross = ndimage.generate_binary_structure(3, 1)
    erosion = int(params["erosion"])
    inner = ndimage.binary_erosion(work, cross, iterations=erosion) if erosion else work.copy()
    while not inner.any() and erosion > 1:
        erosion -= 1
        log.warning("%s: erosion emptied the mask; using %d iteration(s)", name, erosion)
        inner = ndimage.binary_erosion(work, cross, iterations=erosion)
    if not inner.any():
        raise BadInput(f"{name}: the eroded mask is empty (shape too thin for the feature)")

    grid_pts = (np.indices(shape).reshape(3, -1).T + lo) * spacing
    rel = grid_pts - centre_idx * spacing
    dist = np.sqrt((rel**2).sum(1)).reshape(shape)  # mm from the centre (orthogonal axes)
    outside = dist >= radius
    if (inner & outside).any():
        raise BadInput(f"{name}: the inner boundary reaches the sphere (R = {radius:.1f} mm)")
    fixed = inner | outside
    fixed[[0, -1], :, :] = fixed[:, [0, -1], :] = fixed[:, :, [0, -1]] = True

    outer = float(params["outer_value"])
    values = np.where(inner, 0.0, outer)
    r_in = max(0.0, float(np.cbrt(inner.sum() * np.prod(spacing) * 3 / (4 * np.pi))))
    guess = outer * np.clip((dist - r_in) / max(radius - r_in, 1e-6), 0, 1)  # radial shell
    # sub-voxel start values: depth of S_in voxels below the smoothed inner surface
    smooth = ndimage.gaussian_filter(inner.astype(np.float64), 1.0 / spacing)
    gsm = np.sqrt(sum(g**2 for g in np.gradient(smooth, *spacing))) + 1e-12
    l0_start = -np.clip((smooth - 0.5) / gsm, 0.0, None)
    l1_start = radius - dist
    thickness, l0, l1, diagnostics = thickness_between(
        inner, fixed, values, guess, l0_start, l1_start, spacing, params, device)
    diagnostics.update({"grid": list(map(int, shape)), "erosion": erosion,
                        "seconds": time.perf_counter() - started})
    to_grid = np.linalg.inv(affine)
    to_grid[:3, 3] -= lo
    return GeodesicField(thickness, l0, l1, radius, centre, to_grid, diagnostics)
