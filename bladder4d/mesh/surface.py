"""The organ's closed triangle surface in world mm from a mask: cleaning and marching cubes."""

from __future__ import annotations

import logging

import numpy as np
from scipy import ndimage
from skimage.measure import marching_cubes

from bladder4d.errors import BadInput
from bladder4d.geometry import signed_volume
from bladder4d.io.nifti import apply_affine, voxel_sizes

log = logging.getLogger("bladder4d")

MIN_VOXELS = 27  # fewer voxels than a 3x3x3 cube cannot make a meaningful organ surface
# a surface's padded, smoothed grid may hold at most this many voxels (4 GiB of float32): a
# mm smoothing on micrometre voxels (a header's wrong unit) would otherwise ask for 100 GiB
MAX_SURFACE_VOXELS = 1 << 30


def bounding_box(mask: np.ndarray, pad: int = 0) -> tuple[slice, slice, slice]:
    """Slices of a non-empty mask's bounding box grown by ``pad`` voxels (clipped)."""
    box = []
    for d in range(3):
        hit = np.flatnonzero(mask.any(axis=tuple(a for a in range(3) if a != d)))
        box.append(slice(max(hit[0] - pad, 0), min(hit[-1] + 1 + pad, mask.shape[d])))
    return tuple(box)


def enclosed(background: np.ndarray, edges) -> np.ndarray:
    """The mask and its holes, from the labels of its background (0 on the mask): True where
    the label is 0 or one that occurs on none of ``edges`` (arrays of labels: the border the
    background must reach to be outside)."""
    outside = np.zeros(int(background.max()) + 1, dtype=bool)
    for edge in edges:
        outside[edge] = True
    outside[0] = False  # the mask itself
    return ~outside[background]


def holes_filled(mask: np.ndarray) -> np.ndarray:
    """``mask`` (X, Y, Z) bool with its cavities filled: the background components (6-connected)
    that do not reach the array's border. ``ndimage.binary_fill_holes``'s result from one
    labelling instead of its repeated dilations (3-5x faster on an organ's box)."""
    background, _ = ndimage.label(~mask)
    return enclosed(background, (np.take(background, end, axis=axis)
                                 for axis in range(3) for end in (0, -1)))


def border_voxels(mask: np.ndarray) -> int:
    """How many voxels of ``mask`` (X, Y, Z) bool lie on the array's six faces: an organ
    that reaches them is cut by the field of view, its surface closed flat there."""
    return int(np.count_nonzero(mask) - np.count_nonzero(mask[1:-1, 1:-1, 1:-1]))


def largest_component(mask: np.ndarray, name: str = "mask", *,
                      warn: bool = True) -> np.ndarray:
    """The largest 6-connected component with its internal cavities filled (same shape);
    ``warn``: say what was dropped.

    Labelling and filling run on the mask's bounding box (plus one voxel), which on a large
    label map is most of the cost saved.
    """
    mask = np.asarray(mask, dtype=bool)
    if not mask.any():
        raise BadInput(f"{name}: empty mask")
    box = bounding_box(mask, pad=1)
    labels, n = ndimage.label(mask[box])
    sizes = np.bincount(labels.ravel())[1:]
    keep = int(sizes.argmax()) + 1
    if n > 1 and warn:
        log.warning("%s: kept the largest of %d components (%d voxels), dropped %d voxels",
                    name, n, sizes.max(), sizes.sum() - sizes.max())
    if sizes.max() < MIN_VOXELS:
        raise BadInput(f"{name}: only tiny specks ({sizes.max()} voxels at most); no organ found")
    solid = np.zeros(mask.shape, dtype=bool)
    # a zero rim all round: what touches the image border is outside, as on the full image
    solid[box] = holes_filled(np.pad(labels == keep, 1))[1:-1, 1:-1, 1:-1]
    return solid


def boundary_voxel_centres(mask: np.ndarray, affine: np.ndarray) -> np.ndarray:
    """(P, 3) world mm of the boundary voxel centres (inside voxels with a 6-neighbour
    outside): the paper's contour points."""
    edge = mask & ~ndimage.binary_erosion(mask, ndimage.generate_binary_structure(3, 1))
    return apply_affine(affine, np.argwhere(edge).astype(float))


def mask_surface(
    mask: np.ndarray, affine: np.ndarray, smoothing_mm: float = 0.0, name: str = "mask",
    step: int = 1,
) -> tuple[np.ndarray, np.ndarray]:
    """Marching-cubes surface of a binary mask: vertices (V, 3) world mm, triangles (F, 3).

    The mask is reduced to its largest component with its cavities filled, then contoured by
    :func:`solid_surface`.
    """
    return solid_surface(largest_component(mask, name), affine, smoothing_mm, step)


def solid_surface(
    solid: np.ndarray, affine: np.ndarray, smoothing_mm: float = 0.0, step: int = 1,
    smoothing_voxels: float | np.ndarray = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Marching-cubes surface (world mm) of one solid component (bool, X, Y, Z; or values
    in [0, 1] whose 0.5 level is the surface).

    Padded so that an organ touching the border still closes, optionally smoothed (Gaussian,
    sigma ``smoothing_mm`` in mm, and at least ``smoothing_voxels`` grid steps (one number, or
    one per axis), contoured at 0.5 with marching-cubes ``step`` (voxels; > 1 is coarser).
    Triangles are oriented outward also when det(affine) < 0.
    """
    spacing = voxel_sizes(affine)
    sigma = np.maximum(smoothing_mm / spacing, smoothing_voxels)  # grid steps per axis
    pad = 2 + int(np.ceil(3 * sigma.max()))
    box = bounding_box(solid)  # the work follows the organ, not the field of view
    voxels = float(np.prod([b.stop - b.start + 2 * pad for b in box]))
    if voxels > MAX_SURFACE_VOXELS:
        raise BadInput(f"a smoothing of {smoothing_mm:g} mm is {sigma.max():.0f} voxels of "
                       f"{spacing.min():.3g} mm: the organ's grid would grow to "
                       f"{voxels * 4 / 2**30:.0f} GiB; check the voxel size (the header's "
                       "unit or affine), or lower the smoothing")
    solid = np.pad(solid[box].astype(np.float32), pad)
    if sigma.max() > 0:
        solid = ndimage.gaussian_filter(solid, sigma)
    # degenerate triangles arise only where a voxel's value is the level itself (vertices of
    # several edges then meet at its centre); without one, skimage's removal of them (half
    # the time of marching cubes on an organ's box) has nothing to remove: same output
    degenerate = bool(np.any(solid == 0.5))
    verts, faces, _, _ = marching_cubes(solid, 0.5, step_size=step,
                                        allow_degenerate=not degenerate)
    world = apply_affine(affine, verts - pad + [b.start for b in box])
    faces = faces.astype(np.int64)
    if signed_volume(world, faces) < 0:
        faces = faces[:, ::-1].copy()
    return world, faces


def distances_inside(mask: np.ndarray, spacing: np.ndarray) -> np.ndarray:
    """(X, Y, Z) float32: the exact Euclidean distance (mm, on a grid of ``spacing``) of each
    voxel centre of ``mask`` to the nearest centre outside it, 0 outside; beyond the array is
    not outside (scipy's ``distance_transform_edt``, to round-off; the edt package's
    separable transform is 10-15x faster on an organ's box)."""
    import edt

    return edt.edt(np.ascontiguousarray(mask, dtype=bool),
                   anisotropy=tuple(float(s) for s in spacing), black_border=False, parallel=1)


def depth_below_surface(mask: np.ndarray, spacing: np.ndarray) -> np.ndarray:
    """Depth (mm) of each inside voxel centre below the mask's surface (0 outside), (X, Y, Z).

    The surface lies between the last inside and the first outside voxel centres: from the
    exact distance d (mm) to the nearest outside voxel centre, along the unit direction u to
    it, the half voxel on that side is taken off, 0.5 / sqrt(sum (u_i / s_i)^2): half a step
    along any axis of an anisotropic grid (half a slice through thick slices, half a pixel in
    plane) and half a step in every direction of an isotropic one. On the mask's bounding
    box plus one voxel (the distance transform is the costly step).
    """
    spacing = np.asarray(spacing, dtype=np.float64)
    box = bounding_box(mask)
    padded = np.pad(mask[box], 1)  # background all round, even where the box is the grid
    out = np.zeros(mask.shape, dtype=np.float64)
    if np.ptp(spacing) <= 1e-9 * spacing.max():
        # equal voxel sides: half a step in every direction, so the distance alone (the
        # edt package, several times faster than the feature transform) gives the depth
        dist = distances_inside(padded, spacing)
        out[box] = np.where(padded, dist - 0.5 * spacing[0], 0.0)[1:-1, 1:-1, 1:-1]
        return out
    dist, nearest = ndimage.distance_transform_edt(padded, sampling=spacing,
                                                   return_indices=True)
    offsets = [(nearest[d] - np.arange(padded.shape[d]).reshape(
        [-1 if k == d else 1 for k in range(3)])) for d in range(3)]
    with np.errstate(invalid="ignore", divide="ignore"):
        # (u_i / s_i)^2 = (offset_i s_i / |d|)^2 / s_i^2 = offset_i^2 / |d|^2
        inv = np.sqrt(sum(o.astype(np.float64) ** 2 for o in offsets)) / np.maximum(dist, 1e-12)
        half = np.where(dist > 0, 0.5 / np.maximum(inv, 1e-12), 0.0)
    out[box] = np.where(padded, dist - half, 0.0)[1:-1, 1:-1, 1:-1]
    return out


def signed_depth(mask: np.ndarray, spacing: np.ndarray) -> np.ndarray:
    """The signed depth below the mask's surface (mm, float64, (X, Y, Z)):
    :func:`depth_below_surface` inside, minus the same of the complement outside."""
    return depth_below_surface(mask, spacing) - depth_below_surface(~mask, spacing)


def smoothed_depth(mask: np.ndarray, spacing: np.ndarray, *, sigma_mm: float) -> np.ndarray:
    """The signed depth below the mask's surface (mm, > 0 inside, :func:`depth_below_surface`
    on both sides), smoothed by a Gaussian of ``sigma_mm`` with its shrinkage undone; (X, Y, Z).

    A voxelised surface is a staircase: its depth values carry ~0.2 mm of noise at 1 mm
    voxels, more across thick slices, which the feature's inner boundary and start values would
    inherit. Smoothing removes it but moves a curved surface inward: for a smooth depth d,
    G_sigma * d = d + sigma^2 / 2 Laplacian(d) + O(sigma^4), -sigma / r on a sphere of radius r.
    That term is subtracted, its Laplacian taken on the field smoothed once more (finite
    differences amplify what noise is left). Beyond the mask's bounding box plus 4 sigma the
    value is -inf (outside).
    """
    spacing = np.asarray(spacing, dtype=np.float64)
    sigma = sigma_mm / spacing  # voxels per axis
    box = bounding_box(mask, pad=int(np.ceil(4 * sigma.max())) + 2)
    out = np.full(mask.shape, -np.inf, dtype=np.float32)
    out[box] = smoothed_signed(signed_depth(mask[box], spacing), spacing, sigma_mm=sigma_mm)
    return out


def smoothed_signed(signed: np.ndarray, spacing: np.ndarray, *, sigma_mm: float) -> np.ndarray:
    """A signed depth field (mm, > 0 inside; (X, Y, Z) on voxels of ``spacing`` mm) smoothed by
    a Gaussian of ``sigma_mm``, its shrinkage undone (:func:`smoothed_depth`); float32, the
    same shape, the field's edge values held beyond it."""
    spacing = np.asarray(spacing, dtype=np.float64)
    sigma = sigma_mm / spacing
    signed = np.asarray(signed, dtype=np.float32)
    smooth = ndimage.gaussian_filter(signed, sigma, mode="nearest")
    twice = ndimage.gaussian_filter(smooth, sigma, mode="nearest")
    laplacian = sum(np.gradient(np.gradient(twice, spacing[d], axis=d), spacing[d], axis=d)
                    for d in range(3))
    return smooth - 0.5 * sigma_mm**2 * laplacian


def finer_split(spacing: np.ndarray, max_ratio: float) -> np.ndarray:
    """(3,) int: how many finer steps :func:`finer_grid` splits each axis's voxels into (1
    where the axis is no longer than ``max_ratio`` times the smallest voxel size; all 1 when
    ``max_ratio`` <= 0)."""
    spacing = np.asarray(spacing, dtype=np.float64)
    if max_ratio <= 0:
        return np.ones(3, dtype=int)
    return np.where(spacing > max_ratio * spacing.min(),
                    np.ceil(spacing / spacing.min() - 1e-9), 1).astype(int)


def has_thick_slices(spacing: np.ndarray, max_ratio: float) -> bool:
    """Whether :func:`finer_split` splits any axis of voxels of ``spacing`` mm: one longer
    than ``max_ratio`` times the smallest (thick slices)."""
    return bool((finer_split(spacing, max_ratio) > 1).any())


def _linear_along(values: np.ndarray, axis: int, k: int) -> np.ndarray:
    """``values`` linearly interpolated at ``k`` finer centres per voxel along ``axis``
    (index i + (j + 0.5) / k - 0.5, j = 0 .. k - 1; the edge values held beyond the first and
    last centres): one axis at a time is multilinear interpolation, as map_coordinates'
    order 1 with mode "nearest", without its (3, X, Y, Z) coordinate arrays."""
    return _linear_at(values, axis, (np.arange(values.shape[axis] * k) + 0.5) / k - 0.5)


def _linear_at(values: np.ndarray, axis: int, at: np.ndarray) -> np.ndarray:
    """``values`` linearly interpolated along ``axis`` at the fractional indices ``at`` (the
    edge values held beyond the first and last centres)."""
    n = values.shape[axis]
    below = np.floor(at)
    weight = (at - below).reshape([-1 if a == axis else 1 for a in range(values.ndim)])
    lo = np.take(values, np.clip(below, 0, n - 1).astype(int), axis=axis)
    hi = np.take(values, np.clip(below + 1, 0, n - 1).astype(int), axis=axis)
    return lo + weight * (hi - lo)


def _signed_depth_where_interpolated(part: np.ndarray, spacing: np.ndarray,
                                     split: np.ndarray) -> np.ndarray:
    """The signed depth below the surface of ``part`` (X, Y, Z) bool (mm, > 0 inside: as
    :func:`depth_below_surface` inside minus the same outside, the array's surroundings taken
    as outside for the inside and as inside for the outside) where :func:`finer_grid` and
    :func:`resampled_grid` need its value, and +-1 elsewhere (float64).

    Multilinear interpolation along the ``split`` axes (3,) bool (those interpolated)
    followed by a threshold at 0 reads a voxel's value only where one of the cells of 2^k
    voxels it belongs to (k split axes) holds both signs; elsewhere the sign alone decides.
    Those voxels have an opposite voxel within R = the norm of the split axes' voxel sides,
    so each one's nearest opposite voxel centre is found among the offsets within R, nearest
    first, a voxel leaving the search once no later offset can be nearer: 2-10x faster than
    two exact distance transforms of the box on 2.5-5 mm slices (the same depths).
    """
    spacing = np.asarray(spacing, dtype=np.float64)
    shape = part.shape
    inside_side = np.pad(part, 1, constant_values=False)
    # the voxels with an opposite neighbour among the 3^k - 1 of the split axes
    needed = np.zeros(shape, dtype=bool)
    around = [(-1, 0, 1) if s else (0,) for s in split]
    for offset in np.stack(np.meshgrid(*around, indexing="ij"), -1).reshape(-1, 3):
        if not offset.any():
            continue
        window = tuple(slice(1 + o, 1 + o + n) for o, n in zip(offset, shape, strict=True))
        needed |= inside_side[window] != part
    index = np.nonzero(needed)
    is_in = part[index]
    radius = float(np.sqrt((spacing[np.asarray(split)] ** 2).sum()))
    reach = np.floor(radius / spacing + 1e-9).astype(int)
    grid = np.stack(np.meshgrid(*[np.arange(-r, r + 1) for r in reach], indexing="ij"),
                    -1).reshape(-1, 3)
    length = np.sqrt(((grid * spacing) ** 2).sum(1))
    steps = (grid**2).sum(1)
    within = (length <= radius * (1 + 1e-9)) & (steps > 0)
    grid, length, steps = grid[within], length[within], steps[within]
    # nearest first, and of equidistant centres the one fewest steps away (the largest half
    # step, the smallest depth: on 1 x 1 x 3 mm voxels a centre 3 mm across the slices and one
    # 3 mm in plane are equally near, the surface 1.5 and 2.5 mm away): the first one wins
    order = np.lexsort((steps, np.round(length / radius, 9)))
    # one code per position of the box padded by the reach: 1 inside, 0 outside, 2 beyond
    # (opposite to both, as the distance transforms' padding); an offset is then one flat
    # step, and a centre is opposite where its code differs from the voxel's own
    pad = np.maximum(reach, 1)
    code = np.pad(part.astype(np.uint8), [(r, r) for r in pad], constant_values=2)
    strides = np.array([code.shape[1] * code.shape[2], code.shape[2], 1])
    flat = code.ravel()
    at = (np.stack(index, 1) + pad) @ strides
    own = is_in.astype(np.uint8)
    best = np.full(len(is_in), np.inf)
    steps_sq = np.zeros(len(is_in))
    active = np.arange(len(is_in))  # the voxels a later, no nearer, centre could still change
    for k, (offset, dist, count) in enumerate(zip(grid[order], length[order], steps[order],
                                                  strict=True)):
        if k % 8 == 7:  # those with a centre clearly nearer than this one are done
            open_ = best[active] > dist * (1 - 1e-6)
            active, at, own = active[open_], at[open_], own[open_]
            if not len(active):
                break
        new = (flat[at + offset @ strides] != own) & (dist < best[active] * (1 - 1e-9))
        best[active[new]] = dist
        steps_sq[active[new]] = float(count)
    # as depth_below_surface: the half step towards the nearest opposite centre taken off
    inv = np.sqrt(steps_sq) / np.maximum(best, 1e-12)
    depth = best - 0.5 / np.maximum(inv, 1e-12)
    signed = np.where(part, 1.0, -1.0)
    signed[index] = np.where(is_in, depth, -depth)
    return signed


def finer_grid(mask: np.ndarray, affine: np.ndarray, *,
               max_ratio: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """The mask (X, Y, Z) bool with every axis whose voxels are longer than ``max_ratio``
    times the smallest voxel size split into steps no longer than the smallest, and the finer
    grid's (4, 4) affine. Returns the input unchanged when no axis is that long.

    The signed depth below the surface (:func:`depth_below_surface` inside, minus the same
    outside: the surface half a step beyond the last inside centre along each direction) is
    interpolated linearly at the finer centres and thresholded at 0: between two thick slices
    the surface moves continuously instead of by whole slices (shape-based interpolation),
    which is what the feature's erosion and streamlines and the tracking's contours then see.
    The depth is found only at the voxels that the interpolation reads
    (:func:`_signed_depth_where_interpolated`). Works on the mask's bounding box (two voxels
    around).
    """
    spacing = voxel_sizes(affine)
    split = finer_split(spacing, max_ratio)
    if (split == 1).all():
        return mask, affine
    box = bounding_box(mask, pad=2)
    part = mask[box]
    signed = _signed_depth_where_interpolated(part, spacing, split > 1)
    for axis in np.nonzero(split > 1)[0]:
        signed = _linear_along(signed, int(axis), int(split[axis]))
    fine = signed > 0
    start = np.array([b.start for b in box], dtype=np.float64) + 0.5 / split - 0.5
    out = affine.copy()
    out[:3, :3] = affine[:3, :3] / split
    out[:3, 3] = affine[:3, :3] @ start + affine[:3, 3]
    return fine, out


def lattice_steps(spacing: np.ndarray, voxel_mm: float, max_ratio: float) -> np.ndarray:
    """(3,) steps, in voxels of the image, of the working lattice of :func:`resampled_grid`:
    ``voxel_mm`` / spacing along axes whose voxels are shorter than ``voxel_mm`` (merged),
    1 / the split count along axes longer than ``max_ratio`` x ``voxel_mm`` (split into the
    most steps no shorter than ``voxel_mm``, so that no axis is finer than it; none when
    ``max_ratio`` <= 0), 1 elsewhere."""
    spacing = np.asarray(spacing, dtype=np.float64)
    steps = np.ones(3)
    merge = spacing < voxel_mm * (1 - 1e-9)
    steps[merge] = voxel_mm / spacing[merge]
    if max_ratio > 0:
        split = spacing > max_ratio * voxel_mm
        steps[split] = 1.0 / np.floor(spacing[split] / voxel_mm + 1e-9)
    return steps


def _lattice_phase(steps: np.ndarray) -> np.ndarray:
    """(3,) the lattice's phase c per axis: centres at (m + c) step - c image voxels. Split
    axes tile the image's cells (c = 1/2, as :func:`finer_grid`); merged axes start on the
    image's voxel centres (c = 0): a merge by 2 then reads the image's own voxels, where cell
    centres would fall half-way between an inside and an outside voxel, at a depth of exactly
    0, and be cut off all round (3 % of a 15 mm ball's volume at 2 mm)."""
    return np.where(steps > 1 + 1e-9, 0.0, 0.5)


def resampled_grid(mask: np.ndarray, affine: np.ndarray, *, voxel_mm: float,
                   max_ratio: float = 2.0, pad_mm: float = 0.0,
                   with_depth: bool = False) -> tuple[np.ndarray, ...]:
    """The mask (X, Y, Z) bool on a lattice of the image's axes with voxels of about
    ``voxel_mm`` (:func:`lattice_steps`): finer voxels merged, thick slices split; and the
    result's (4, 4) affine.

    The lattice is fixed by the image grid and the steps alone (:func:`_lattice_phase`), so
    two masks of one image on the same steps lie on one lattice (:func:`lattice_index`). As
    :func:`finer_grid`, the signed depth below the surface is interpolated linearly and
    thresholded at 0; a distance is smooth, so reading it on a coarser lattice moves the
    surface by a small part of a voxel. Works on the mask's bounding box (two voxels
    around, and ``pad_mm`` more). ``with_depth``: the interpolated signed depth itself (mm,
    > 0 inside, float64) is returned too, as a third array on the same lattice.
    """
    spacing = voxel_sizes(affine)
    steps = lattice_steps(spacing, voxel_mm, max_ratio)
    phase = _lattice_phase(steps)
    tight = bounding_box(mask)
    grow = 2 + np.ceil(pad_mm / spacing).astype(int)
    box = tuple(slice(max(b.start - g, 0), min(b.stop + g, n))
                for b, g, n in zip(tight, grow, mask.shape, strict=True))
    part = mask[box]
    if with_depth:
        signed = signed_depth(part, spacing)
    else:  # the depth is read only along the axes whose lattice falls between voxel centres
        between = np.abs(steps - np.round(steps)) > 1e-9
        signed = _signed_depth_where_interpolated(part, spacing, between)
    first = np.zeros(3)
    for axis in range(3):
        lo, hi = box[axis].start, box[axis].stop - 1            # image indices of the box
        step, c = steps[axis], phase[axis]
        m0 = int(np.ceil((lo + c) / step - c - 1e-9))
        m1 = int(np.floor((hi + c) / step - c + 1e-9))
        first[axis] = m0
        signed = _linear_at(signed, axis, (np.arange(m0, m1 + 1) + c) * step - c - lo)
    # a lattice point half-way between an inside and an outside voxel lies on the image's
    # own voxel surface, at a depth of exactly 0 (one step of 2.5 voxels in two is there):
    # every other one of the whole lattice is inside, so that these ties neither shrink nor
    # grow the organ, and are decided alike in every frame
    # (round-off leaves a tie a hair off 0 on either side: both halves are set)
    inside = signed > 0
    tie = np.nonzero(np.abs(signed) < 1e-9 * spacing.max())
    inside[tie] = (sum(i + int(m) for i, m in zip(tie, first, strict=True)) % 2) == 0
    out = affine.copy()
    out[:3, :3] = affine[:3, :3] * steps
    out[:3, 3] = affine[:3, :3] @ ((first + phase) * steps - phase) + affine[:3, 3]
    return (inside, out, signed) if with_depth else (inside, out)


def lattice_index(image_affine: np.ndarray, grid_affine: np.ndarray) -> np.ndarray:
    """(3,) int: the index, on the lattice of :func:`resampled_grid` or :func:`finer_grid`
    (centres at (m + c) step - c image voxels, :func:`_lattice_phase`), of voxel 0 of a grid
    of that lattice with the (4, 4) affine ``grid_affine``; the image's own grid is the
    lattice of step 1."""
    to_image = np.linalg.inv(image_affine)
    steps = np.diag(to_image[:3, :3] @ grid_affine[:3, :3])
    phase = _lattice_phase(steps)
    start = to_image[:3, :3] @ grid_affine[:3, 3] + to_image[:3, 3]
    return np.round((start + phase) / steps - phase).astype(int)
