"""The geodesic shape feature f = R / G (Makki et al. 2020) of a binary mask.

Between S_in (the mask eroded by 1 mm, h = 0) and the outside of the sphere of radius
R = radius_factor * l around the mask's centroid (h = outer_value), with l = 2 sqrt(5 lambda_max)
the major-axis length of the solid ellipsoid with the mask's second moments, solve Laplace for
h; T = grad h / |grad h|; solve grad L0 . T = 1 from S_in and -grad L1 . T = 1 from the sphere
with upwind differences (Yezzi & Prince 2003); G = L0 + L1.

Erosion: by default Euclidean (the voxels deeper than 1 mm below the mask surface, which at
1 mm voxels is the depth of the paper's one-voxel cross, with sub-voxel start values); the
paper's cross is ``erosion = "cross"``. The Euclidean erosion reads the signed depth smoothed
over ``surface_smoothing`` erosion depths, its shrinkage of curved surfaces undone
(:func:`~bladder4d.mesh.surface.smoothed_depth`), so the voxel staircase does not show in
f. L0 starts at minus each S_in voxel's depth below the inner surface and L1 is exact outside
the sphere (R - |x - c| <= 0), so neither boundary adds a staircase bias. In upwind order
the L0/L1 equations are triangular: they are solved exactly by one pass in that order (the
ordered traversal, features/lengths.py), or by relaxation sweeps (``length_solver =
"relaxation"``, the same fixed point). Thick slices are first resampled
onto a finer grid of nearly cubic voxels (:func:`finer_grid`: the signed depth below the
surface interpolated, so that the surface between slices is no longer a staircase); the
anisotropic stencil handles what remains. A large organ on fine pixels is solved on coarser
voxels instead, so that the sphere is at most ``max_cells`` voxels across (the cost grows
with its volume in voxels). Distances are in mm.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
import torch
from scipy import ndimage
from scipy.spatial import cKDTree

from bladder4d.errors import BadInput
from bladder4d.features.laplace import multigrid_size, solve_laplace
from bladder4d.features.lengths import (
    increasing_order,
    ordered_solve,
    relax,
    sub_order,
    upwind_table,
)
from bladder4d.io.nifti import subgrid_affine, voxel_sizes, world_to_voxel
from bladder4d.mesh.surface import (
    bounding_box,
    depth_below_surface,
    finer_grid,
    largest_component,
    lattice_index,
    lattice_steps,
    resampled_grid,
    smoothed_depth,
    smoothed_signed,
)

log = logging.getLogger("bladder4d")

# the coarsest bound on the working grid accepted: a sphere 32 voxels across still holds an
# organ ~10 voxels long, which is about where a shape stops being seen
MIN_CELLS = 32


@dataclass
class ThicknessField:
    """Fields on the working grid (X, Y, Z) in mm and how to map world points onto it."""

    thickness: np.ndarray    # G = L0 + L1, mm; NaN where undefined (off the shell and rim)
    l0: np.ndarray
    l1: np.ndarray
    radius: float            # R, mm
    centre: np.ndarray       # (3,) world mm
    to_grid: np.ndarray      # (4, 4) world mm -> working-grid voxel index
    diagnostics: dict
    h: np.ndarray            # the Laplace solution (float32): the next frame's initial guess
    origin: np.ndarray       # (3,) int: index of the working grid's [0, 0, 0] on its lattice
    #                          (mesh.surface.lattice_index), the same for every frame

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


def working_voxel(mask: np.ndarray, affine: np.ndarray, *, radius_factor: float,
                  max_cells: int) -> float:
    """The working grid's voxel side (mm) for a sphere's diameter of at most ``max_cells``
    voxels: 2R / ``max_cells`` with R = ``radius_factor`` x the principal-axis length of the
    whole mask (its other components included: this only sizes the grid), and never finer
    than the image's smallest voxel side; that side when ``max_cells`` is 0."""
    finest = float(voxel_sizes(affine).min())
    if max_cells <= 0:
        return finest
    length, _ = principal_axis_length(np.asarray(mask, dtype=bool), affine)
    return max(finest, 2.0 * radius_factor * length / max_cells)


def thickness_between(
    inner: np.ndarray,
    fixed: np.ndarray,
    values: np.ndarray,
    *,
    guess: np.ndarray,
    l0_start: np.ndarray,
    l1_start: np.ndarray,
    spacing_mm,
    laplace_solver: str = "multigrid",
    laplace_tolerance: float = 1e-4,
    length_solver: str = "ordered",
    length_tolerance_mm: float = 1e-4,
    max_iterations: int = 20000,
    dtype: str = "float32",
    device: str = "cpu",
    near: np.ndarray | None = None,
):
    """G = L0 + L1 (mm) on a grid (X, Y, Z) between the inner set and the other fixed voxels.

    Parameters
    ----------
    inner : (X, Y, Z) bool
        S_in, where h = 0.
    fixed : (X, Y, Z) bool
        S_in, the outer region and the grid's faces: Dirichlet voxels with ``values``.
    guess : (X, Y, Z)
        Initial h.
    l0_start, l1_start : (X, Y, Z) mm
        L0's values on S_in and L1's on the fixed voxels outside S_in (exact signed
        distances there remove the staircase bias).
    spacing_mm : (3,)
        Voxel sizes.
    laplace_solver, laplace_tolerance
        ``multigrid`` | ``cg`` | ``jacobi`` and the relative residual it stops at.
    length_solver, length_tolerance_mm
        ``ordered`` (exact, one pass) | ``relaxation`` and the largest change it stops at.
    near : (X, Y, Z) bool, optional
        The voxels where G will be read; L0 is then solved only up to the highest h among
        them, which is exact there (L0 at a voxel depends on lower h only) and skips most of
        the shell.

    Returns
    -------
    (G, L0, L1, diagnostics): G is NaN where it is not computed (off the shell and its rim
    inside S_in, beyond ``near``'s level); ``diagnostics["h"]`` is the Laplace solution.
    """
    spacing = spacing_mm
    torch_dtype = torch.float64 if dtype == "float64" else torch.float32
    t = lambda a: torch.as_tensor(a, dtype=torch_dtype, device=device)  # noqa: E731
    started = time.perf_counter()
    lap = solve_laplace(torch.as_tensor(fixed, device=device), t(values), spacing, t(guess),
                        laplace_tolerance, max_iterations, laplace_solver)
    real = np.float64 if dtype == "float64" else np.float32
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
        band = bounding_box(near)
        l0_region = shell & (h <= h[band][near[band] & shell[band]].max())
    diagnostics = {"laplace_iterations": lap.iterations, "laplace_residual": lap.residual,
                   "laplace_seconds": laplace_seconds, "h": h.astype(np.float32, copy=False)}
    del lap
    iterate = length_solver == "relaxation"
    tol, cap = length_tolerance_mm, max_iterations
    lengths, sweeps, change = [], [], 0.0
    l1_region = shell | rim  # holds L0's region
    if not iterate:  # one sort of h serves both ordered passes
        flat = np.flatnonzero(l1_region)
        l1_order = increasing_order(h.ravel()[flat])
        orders = {True: sub_order(l1_order, l0_region.ravel()[flat]), False: l1_order}
        del flat
    # one table at a time: L0 on the shell up to the surface level, L1 on the shell and rim
    for start, region, lower in ((l0, l0_region, True), (l1, l1_region, False)):
        table = upwind_table(h, region, spacing, lower, real)
        if iterate:
            result, n_sweeps, last = relax(start, *table, tol, cap, device)
            sweeps.append(n_sweeps)
            change = max(change, last)
        else:
            result = ordered_solve(start, h, *table, lower, orders[lower])
            sweeps.append(0)
        del table
        lengths.append(result)
    l0, l1 = lengths
    diagnostics.update({"l0_sweeps": sweeps[0], "l1_sweeps": sweeps[1],
                        "length_change": change})
    thickness = np.where(l0_region | rim, l0 + l1, np.nan)
    return thickness, l0, l1, diagnostics


def _copy_overlap(out: np.ndarray, out_origin, values: np.ndarray,
                  values_origin) -> np.ndarray:
    """``out`` with ``values`` copied into it where the two overlap on one lattice, each
    array's voxel 0 at its ``*_origin`` (3,) on that lattice; returns ``out``."""
    out_origin, values_origin = np.asarray(out_origin), np.asarray(values_origin)
    src_lo = np.maximum(out_origin, values_origin)
    src_hi = np.minimum(out_origin + np.array(out.shape),
                        values_origin + np.array(values.shape))
    if np.all(src_hi > src_lo):
        out[tuple(slice(a - o, b - o) for a, b, o in
                  zip(src_lo, src_hi, out_origin, strict=True))] = \
            values[tuple(slice(a - o, b - o) for a, b, o in
                         zip(src_lo, src_hi, values_origin, strict=True))]
    return out


def _inner_boundary(work: np.ndarray, spacing: np.ndarray, length: float, *, erosion: str,
                    depth_mm: float, iterations: int, fraction: float, smoothing: float,
                    name: str, below: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray, float]:
    """S_in and the L0 start values on it (<= 0 mm: minus the depth below the inner surface).

    ``erosion = "euclidean"``: the voxels deeper than ``depth_mm`` (or ``fraction`` * l when
    that is > 0: scale-invariant) below the mask surface, with sub-voxel start values; the
    depth is first smoothed with sigma = ``smoothing`` x that depth when ``smoothing`` > 0
    (:func:`smoothed_depth`; relative to the depth, so a scale-invariant erosion stays so),
    or ``below`` is that smoothed depth (mm, on ``work``'s grid) where the caller read it from
    finer voxels. ``erosion = "cross"``: ``iterations`` of the 6-connected cross (the
    paper), shrunk with a warning if it would leave nothing. Returns (inner, l0_start, the
    depth in mm for euclidean or the iterations for cross).
    """
    if erosion not in ("euclidean", "cross"):
        raise BadInput(f"feature.erosion must be euclidean or cross, got {erosion!r}")
    if erosion == "euclidean":
        depth = fraction * length if fraction > 0 else depth_mm
        if below is None:
            below = (smoothed_depth(work, spacing, sigma_mm=smoothing * depth) if smoothing > 0
                     else depth_below_surface(work, spacing))
        if smoothing > 0 and not (below > depth).any():  # a wall thinner than the smoothing
            below = depth_below_surface(work, spacing)
            if (below > depth).any():  # said where the raw depth does leave an inner boundary
                log.warning("%s: thinner than the depth smoothing (sigma %.2f mm); the raw "
                            "depth is used", name, smoothing * depth)
        box = bounding_box(work, pad=1)
        below = below[box]
        inner = np.zeros_like(work)
        inner[box] = below > depth
        if not inner.any():
            raise BadInput(f"{name}: a {depth:.2f} mm erosion leaves nothing (shape too thin "
                           "for the feature)")
        start = np.zeros(work.shape, dtype=np.float32)
        start[box] = np.where(inner[box], depth - below, 0.0)
        return inner, start, float(depth)
    cross = ndimage.generate_binary_structure(3, 1)
    erosion = int(iterations)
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


def geodesic_field(
    mask: np.ndarray,
    affine: np.ndarray,
    *,
    erosion: str = "euclidean",
    erosion_depth_mm: float = 1.0,
    erosion_iterations: int = 1,
    erosion_fraction: float = 0.0,
    surface_smoothing: float = 1.5,
    radius_factor: float = 0.8,
    outer_value: float = 1e4,
    laplace_solver: str = "multigrid",
    laplace_tolerance: float = 1e-4,
    length_solver: str = "ordered",
    length_tolerance_mm: float = 1e-4,
    max_iterations: int = 20000,
    margin_voxels: int = 2,
    resample_ratio: float = 2.0,
    max_cells: int = 190,
    working_voxel_mm: float | None = None,
    dtype: str = "float32",
    device: str = "cpu",
    previous: ThicknessField | None = None,
    name: str = "mask",
) -> ThicknessField:
    """G, L0, L1 and f = R / G of a boolean mask (X, Y, Z) with a (4, 4) voxel -> world mm
    affine (orthogonal axes; any voxel sizes, rotation and flips).

    Parameters (defaults: the packaged ``[feature]`` values; TOML keys in parentheses)
    ----------
    erosion : ``euclidean`` (the voxels deeper than ``erosion_depth_mm`` below the surface,
        or ``erosion_fraction`` * l when that is > 0) | ``cross`` (``erosion_iterations`` of
        the 6-connected cross, the paper).
    surface_smoothing : euclidean erosion: the mask's signed depth is smoothed by a Gaussian
        of sigma = this x the erosion depth (1.5 mm by default), its shrinkage of curved
        surfaces undone, before S_in and the L0 start values are read from it; the voxel
        staircase (thick slices most) then no longer shows in f. 0: the raw depth.
    radius_factor : R = radius_factor * l, l the principal-axis length (mm).
    outer_value : h outside the sphere (h = 0 on S_in).
    laplace_solver, laplace_tolerance : ``multigrid`` | ``cg`` | ``jacobi``; relative residual.
    length_solver, length_tolerance_mm : ``ordered`` | ``relaxation``; its stopping change.
    max_iterations : cap of every iterative solve.
    margin_voxels : (margin) padding of the working grid around the sphere (multigrid: at
        most; less where the grid size that the V-cycle halves would step up for it).
    resample_ratio : (resample_ratio) axes whose voxels are longer than this times the
        smallest voxel size are split first (:func:`finer_grid`); 0 works on the image's own
        grid.
    max_cells, working_voxel_mm : (max_cells) the sphere's diameter spans at most
        ``max_cells`` voxels of the working grid: where the image's voxels are finer than
        2R / ``max_cells`` mm, the mask is resampled onto voxels of that size
        (:func:`working_voxel`, :func:`~bladder4d.mesh.surface.resampled_grid`; thick
        slices split as by ``resample_ratio``), which bounds the cost of a large organ on
        fine pixels (a lattice that only merges voxels takes R, the sphere's centre and S_in's
        smoothed depth from the image's finer voxels); 0: no bound. ``working_voxel_mm``
        sets that voxel size instead (a sequence passes its reference frame's, so that every
        frame lies on one lattice).
    dtype : ``float32`` | ``float64``. device : torch device of the Laplace solve.
    previous : the field of the previous frame of the same image grid; its Laplace solution
        is the initial guess where the working grids overlap (consecutive frames differ
        little, so CG needs fewer iterations; the converged result does not depend on it).
    name : how messages name the mask.
    """
    started = time.perf_counter()
    if not mask.any():
        raise BadInput(f"{name}: empty mask")
    if 0 < max_cells < MIN_CELLS:
        raise BadInput(f"feature.max_cells must be 0 (no bound) or at least {MIN_CELLS}, "
                       f"got {max_cells}")
    image_affine = affine
    if working_voxel_mm is None and max_cells > 0:
        working_voxel_mm = working_voxel(mask, affine, radius_factor=radius_factor,
                                         max_cells=max_cells)
    coarser = (working_voxel_mm is not None
               and working_voxel_mm > voxel_sizes(affine).min() * (1 + 1e-6))
    lattice_depth = None  # a merged lattice's smoothed depth, interpolated from the image
    # a lattice that only merges the image's voxels (no thick slices split) reads what the
    # finer voxels show from them, not from its own mask, whose staircase depends on where
    # the lattice falls on the organ: the principal axes (R and the sphere's centre) and,
    # with the euclidean erosion's smoothing, the depth that S_in and L0's start values come
    # from. Across split slices the interpolated depth is no distance (its slope along them
    # is not 1), so the lattice's own mask gives it there, as the finer grid does unbounded
    merged = coarser and bool((lattice_steps(voxel_sizes(affine), working_voxel_mm,
                                             resample_ratio) >= 1 - 1e-9).all())
    if coarser:
        # the other components dropped (and named) on the image's grid; what the resampling
        # itself cuts off below is debris of thin parts, dropped silently
        box = bounding_box(mask, pad=1)
        whole = np.zeros(mask.shape, dtype=bool)
        whole[box] = largest_component(mask[box], name)
        sigma_mm = 0.0
        if merged:
            length, centre = principal_axis_length(whole[box], subgrid_affine(affine, [
                b.start for b in box]))
            if erosion == "euclidean":
                sigma_mm = surface_smoothing * (erosion_fraction * length
                                                if erosion_fraction > 0 else erosion_depth_mm)
        if sigma_mm > 0:  # the box wide enough for the smoothing, as smoothed_depth's
            mask, affine, raw = resampled_grid(
                whole, affine, voxel_mm=working_voxel_mm, max_ratio=resample_ratio,
                pad_mm=4 * sigma_mm + 2 * working_voxel_mm, with_depth=True)
            lattice_depth = smoothed_signed(raw, voxel_sizes(affine), sigma_mm=sigma_mm)
        else:
            mask, affine = resampled_grid(whole, affine, voxel_mm=working_voxel_mm,
                                          max_ratio=resample_ratio)
    elif resample_ratio > 0:
        mask, affine = finer_grid(mask, affine, max_ratio=resample_ratio)
    spacing = voxel_sizes(affine)
    # the organ's bounding box: a large image (a label map) costs no more than the organ
    box = bounding_box(mask, pad=1)
    offset = np.array([b.start for b in box])
    solid = largest_component(mask[box], name, warn=not coarser)  # names what it drops
    if not merged:
        length, centre = principal_axis_length(solid, subgrid_affine(affine, offset))
    radius = radius_factor * length
    # working grid, in the image's index space: the sphere's bounding box, one fixed voxel
    # beyond it and a margin
    centre_idx = world_to_voxel(affine, centre)
    # (a radius of a whole number of voxels, as a bounded grid's is, to round-off: that many)
    half = np.ceil(radius / spacing - 1e-6).astype(int) + 1
    shape = 2 * half + 1
    margin = np.full(3, margin_voxels)
    if laplace_solver == "multigrid":
        # padded at the far side (outside the sphere) to a size the V-cycle halves; the margin
        # shrinks where it alone would push that size up a step (145 -> 161 voxels, +40 % of
        # the solve, for a sphere 2 voxels wider)
        sized = np.array([multigrid_size(int(n)) for n in shape])
        margin = np.minimum(margin, (sized - shape) // 2)
        shape = sized
    else:
        shape = shape + 2 * margin
    lo = np.floor(centre_idx).astype(int) - half - margin
    work = _copy_overlap(np.zeros(shape, dtype=bool), lo, solid, offset)
    below = None
    if lattice_depth is not None:  # outside the organ's lattice mask S_in cannot lie
        below = _copy_overlap(np.full(shape, -np.inf, dtype=lattice_depth.dtype), lo,
                              lattice_depth, np.zeros(3, dtype=int))
        below[~work] = np.minimum(below[~work], 0.0)

    inner, l0_start, erosion_done = _inner_boundary(
        work, spacing, length, erosion=erosion, depth_mm=erosion_depth_mm,
        iterations=erosion_iterations, fraction=erosion_fraction,
        smoothing=surface_smoothing, name=name, below=below)

    # mm from the sphere's centre on the working grid (orthogonal axes), by broadcasting
    real = np.float64 if dtype == "float64" else np.float32
    axes = [((np.arange(n) + lo[d] - centre_idx[d]) * spacing[d]).astype(real)
            for d, n in enumerate(shape)]
    dist = np.sqrt(axes[0][:, None, None] ** 2 + axes[1][None, :, None] ** 2
                   + axes[2][None, None, :] ** 2)
    outside = dist >= radius
    if (inner & outside).any():
        raise BadInput(f"{name}: the inner boundary reaches the sphere (R = {radius:.1f} mm)")
    fixed = inner | outside
    fixed[[0, -1], :, :] = fixed[:, [0, -1], :] = fixed[:, :, [0, -1]] = True

    outer = float(outer_value)
    values = np.where(inner, 0, outer).astype(real)
    # initial h: the harmonic profile between concentric spheres of the same volumes
    r_in = max(0.5, float(np.cbrt(inner.sum() * np.prod(spacing) * 3 / (4 * np.pi))))
    r_in = min(r_in, 0.99 * radius)
    with np.errstate(divide="ignore"):
        guess = outer * (1 / r_in - 1 / np.maximum(dist, r_in)) / (1 / r_in - 1 / radius)
    # the working grid's place on the image's lattice of its voxel size, which consecutive
    # frames share
    origin = lattice_index(image_affine, affine) + lo
    to_grid = np.linalg.inv(subgrid_affine(affine, lo))
    if previous is not None and np.allclose(previous.to_grid[:3, :3], to_grid[:3, :3]):
        _copy_overlap(guess, origin, previous.h, previous.origin)  # where both grids are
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
        inner, fixed, values, guess=guess, l0_start=l0_start, l1_start=l1_start,
        spacing_mm=spacing, laplace_solver=laplace_solver, laplace_tolerance=laplace_tolerance,
        length_solver=length_solver, length_tolerance_mm=length_tolerance_mm,
        max_iterations=max_iterations, dtype=dtype, device=device, near=near)
    diagnostics.update({"grid": list(map(int, shape)), "erosion": erosion_done,
                        "working_voxel_mm": float(spacing.min()),
                        "seconds": time.perf_counter() - started})
    h = diagnostics.pop("h")
    return ThicknessField(thickness, l0, l1, radius, centre, to_grid, diagnostics, h, origin)
