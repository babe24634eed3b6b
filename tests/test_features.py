import json

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from bladder4d import config
from bladder4d.errors import BadInput
from bladder4d.features import covariance_features, geodesic_field, strain
from bladder4d.features.covariance import covariance_eigenvalues
from bladder4d.features.geodesic import thickness_between
from bladder4d.features.laplace import Multigrid, multigrid_size, solve_laplace
from bladder4d.features.stencils import neighbour_sum, neighbour_sum_conv3d
from bladder4d.mesh import QuadMesh, mask_surface, quad_remesh
from tests.conftest import ball, shared_file

P = config.feature_options(config.defaults())


def test_slice_and_conv3d_stencils_agree():
    h = torch.rand(12, 13, 14, dtype=torch.float64)
    assert torch.allclose(neighbour_sum(h, (1, 0.8, 1.5)), neighbour_sum_conv3d(h, (1, 0.8, 1.5)),
                          atol=1e-12)


def test_cg_and_jacobi_agree_on_laplace():
    n = 20
    fixed = torch.zeros((n, n, n), dtype=torch.bool)
    fixed[[0, -1]] = fixed[:, [0, -1]] = fixed[:, :, [0, -1]] = True
    values = torch.zeros((n, n, n), dtype=torch.float64)
    values[-1] = 1.0
    a = solve_laplace(fixed, values, (1, 1, 1), torch.zeros_like(values), 1e-10, 5000, "cg")
    b = solve_laplace(fixed, values, (1, 1, 1), torch.zeros_like(values), 1e-8, 20000, "jacobi")
    assert a.residual < 1e-10
    assert torch.allclose(a.h, b.h, atol=1e-5)


def test_multigrid_preconditioned_cg_agrees_with_cg_in_few_iterations():
    n = 41  # odd: three grid levels
    g = np.indices((n, n, n)).astype(float) - (n - 1) / 2
    r = np.sqrt(((g / np.array([1.0, 0.7, 0.5]).reshape(3, 1, 1, 1)) ** 2).sum(0))
    fixed = torch.as_tensor((r <= 8) | (r >= 19))
    fixed[[0, -1]] = fixed[:, [0, -1]] = fixed[:, :, [0, -1]] = True
    values = torch.as_tensor(np.where(r <= 8, 0.0, 1.0))
    start = torch.zeros_like(values)
    plain = solve_laplace(fixed, values, (1, 1, 1.5), start, 1e-10, 5000, "cg")
    multi = solve_laplace(fixed, values, (1, 1, 1.5), start, 1e-10, 5000, "multigrid")
    assert multi.residual < 1e-10 and plain.residual < 1e-10
    assert torch.allclose(multi.h, plain.h, atol=1e-8)
    assert multi.iterations * 4 < plain.iterations


def test_working_grids_are_padded_to_sizes_that_coarsen_fully():
    for n in range(9, 400):
        m = multigrid_size(n)
        assert n <= m <= max(n + 2, 1.13 * n)
        while m > 17:  # halving keeps it odd down to the coarsest grid
            assert m % 2 == 1
            m = (m + 1) // 2
    free = torch.ones((multigrid_size(127),) * 3)
    free[[0, -1]] = free[:, [0, -1]] = free[:, :, [0, -1]] = 0
    assert [level.free.shape[0] for level in Multigrid(free, (1, 1, 1)).levels] == [129, 65, 33,
                                                                                 17, 9]
    # (unpadded, a 127 grid stops coarsening at 64^3.) The feature's grids are padded:
    field = geodesic_field(ball(60, 15.0), np.eye(4), **P)
    assert all(multigrid_size(n) == n for n in field.diagnostics["grid"])


def test_the_margin_gives_way_where_it_would_step_the_grid_size_up():
    # a ball whose sphere (R = 1.6 a = 29.6 mm) needs 63 voxels: the 2-voxel margin would make
    # it 67, padded to 73; one voxel of margin fits in 65
    a, n = 18.5, 80
    mask, c = ball(n, a), (n - 1) / 2
    field = geodesic_field(mask, np.eye(4), **P)
    assert field.diagnostics["grid"] == [65, 65, 65]
    # the same G as with the full margin (plain CG works on the unpadded 67 grid)
    full = geodesic_field(mask, np.eye(4), **dict(P, laplace_solver="cg"))
    assert full.diagnostics["grid"] == [67, 67, 67]
    points = _sphere_points(400, a - 0.5, c)
    g, g_full = field.sample(points)["thickness"], full.sample(points)["thickness"]
    assert np.abs(g - g_full).max() < 1e-3 * g_full.mean()


def test_axis_aligned_slab_thickness_is_exact():
    n, x_in, x_out = 30, 4, 25
    x = np.broadcast_to(np.arange(n, dtype=float)[:, None, None], (n, n, n))
    inner = x <= x_in
    outside = x >= x_out
    fixed = inner | outside
    fixed[:, [0, -1]] = fixed[:, :, [0, -1]] = True
    exact_h = np.clip((x - x_in) / (x_out - x_in), 0, 1) * 1e4  # the linear solution
    g, l0, l1, diag = thickness_between(
        inner, fixed, exact_h, guess=exact_h * 0.5, l0_start=x - x_in, l1_start=x_out - x,
        spacing_mm=(1.0, 1.0, 1.0), dtype="float64", laplace_tolerance=1e-12,
        length_tolerance_mm=1e-10)
    shell = ~fixed
    assert np.abs(g[shell] - (x_out - x_in)).max() < 1e-6
    assert np.abs(l0[shell] - (x - x_in)[shell]).max() < 1e-6


@pytest.mark.parametrize("n", [64, 96])
def test_concentric_spheres_thickness_within_0_3_voxel(n):
    c = (n - 1) / 2
    r1, r2 = n * 0.15, n * 0.45
    g = np.indices((n, n, n)).astype(float)
    dist = np.sqrt(((g - c) ** 2).sum(0))
    inner, outside = dist <= r1, dist >= r2
    fixed = inner | outside
    fixed[[0, -1]] = fixed[:, [0, -1]] = fixed[:, :, [0, -1]] = True
    values = np.where(inner, 0.0, 1e4)
    guess = np.clip((dist - r1) / (r2 - r1), 0, 1) * 1e4
    gth, _, _, _ = thickness_between(inner, fixed, values, guess=guess, l0_start=dist - r1,
                                     l1_start=r2 - dist, spacing_mm=(1.0, 1.0, 1.0))
    err = np.abs(gth[~fixed] - (r2 - r1))
    assert err.mean() <= 0.3


def _sphere_points(n: int, radius: float, centre: float, seed: int = 0) -> np.ndarray:
    u = np.random.default_rng(seed).normal(size=(n, 3))
    return u / np.linalg.norm(u, axis=1, keepdims=True) * radius + centre


def test_ball_feature_matches_the_analytic_value():
    a, n = 20.0, 80
    mask = ball(n, a)
    field = geodesic_field(mask, np.eye(4), **P)  # Euclidean erosion by e = 1 mm
    f = field.sample(_sphere_points(400, a - 0.5, (n - 1) / 2))["geodesic"]
    a_digital = np.cbrt(mask.sum() * 3 / (4 * np.pi))  # the digital ball's radius
    e = P["erosion_depth_mm"]
    assert field.radius == pytest.approx(1.6 * a, rel=0.02)
    # f = R / (R - (a - e)) = 1.6a / (0.6a + e); measured 0.02 % off (0.17 % with the raw depth)
    assert f.mean() == pytest.approx(field.radius / (field.radius - a_digital + e), rel=0.01)
    assert f.mean() == pytest.approx(1.6 * a_digital / (0.6 * a_digital + e), rel=0.025)


def _assert_ball_feature_unbiased(mask, affine, a: float, spacing: np.ndarray,
                                  spread: float = 0.015) -> None:
    """Mean f of a digital ball of radius ``a`` mm 0.5 mm inside its surface within 0.5 % of
    R / (R - a + e), a from its volume; spread (std / mean) at most ``spread``."""
    field = geodesic_field(mask, affine, **P)
    f = field.sample(_sphere_points(400, a - 0.5, 0.0))["geodesic"]
    a_digital = np.cbrt(mask.sum() * spacing.prod() * 3 / (4 * np.pi))
    expected = field.radius / (field.radius - a_digital + P["erosion_depth_mm"])
    assert f.mean() == pytest.approx(expected, rel=0.005)
    assert f.std() / f.mean() <= spread


def test_ball_feature_on_thick_slices_is_unbiased():
    # 1 x 1 x 1.5 mm: the erosion depth is measured from the surface half a voxel beyond the
    # last inside centre along the direction to it (half a slice along z); measured -0.03 %
    # bias and 0.78 % spread with the depth smoothed (1.11 % without; with half the smallest
    # step everywhere: +0.65 % bias)
    a, spacing = 20.0, np.array([1.0, 1.0, 1.5])
    mask, affine = _ball_on_grid(a, spacing)
    _assert_ball_feature_unbiased(mask, affine, a, spacing)


def test_thick_slices_are_resampled_with_a_surface_between_the_slices():
    from bladder4d.features.geodesic import finer_grid
    from bladder4d.io.nifti import voxel_sizes
    from bladder4d.mesh.surface import bounding_box

    a, spacing = 20.0, np.array([1.0, 1.0, 3.0])
    mask, affine = _ball_on_grid(a, spacing)
    fine, fine_affine = finer_grid(mask, affine)
    assert np.allclose(voxel_sizes(fine_affine), [1.0, 1.0, 1.0])
    # the finer grid's centres subdivide the thick voxels: a third of a slice apart, the
    # first one a third of a slice below the first centre of the mask's box
    assert np.allclose(fine_affine[:3, :3] * [1, 1, 3], affine[:3, :3])
    start = np.array([s.start for s in bounding_box(mask, pad=2)])
    assert np.allclose(fine_affine[:3, 3], affine[:3, :3] @ (start - [0, 0, 1 / 3])
                       + affine[:3, 3])
    # the surface moves between the slices: the finer ball is rounder than the staircase
    assert fine.sum() * 1.0 == pytest.approx(4 / 3 * np.pi * a**3, rel=0.01)  # mm^3
    assert finer_grid(mask, np.diag([1.0, 1.0, 1.5, 1.0]))[0] is mask  # not thick enough
    # the feature of the ball at 1 x 1 x 3 mm (measured: bias -0.38 %, spread 0.83 % with the
    # depth smoothed, 1.35 % without; on the 3 mm grid itself +2.2 % and 2.1 %)
    _assert_ball_feature_unbiased(mask, affine, a, spacing, spread=0.01)


def test_smoothed_depth_removes_the_staircase_and_keeps_the_radius():
    """On a digital ball the smoothed signed depth is closer to the analytic a - |x| than the
    raw depth near the surface, and (its shrinkage sigma^2 / a undone) far less biased
    inward than a plain Gaussian of the same sigma."""
    from scipy import ndimage

    from bladder4d.mesh.surface import depth_below_surface, smoothed_depth

    sigma = 1.5
    for a, spacing in ((12.0, np.array([1.0, 1.0, 1.0])), (14.0, np.array([0.8, 1.0, 1.2]))):
        n = np.ceil(2 * (a + 12) / spacing).astype(int)
        x = [(np.arange(k) - (k - 1) / 2) * s for k, s in zip(n, spacing, strict=True)]
        radius = np.sqrt(x[0][:, None, None] ** 2 + x[1][None, :, None] ** 2
                         + x[2][None, None, :] ** 2)
        mask = radius <= a
        truth = a - radius
        band = np.abs(truth) < 1.5
        raw = depth_below_surface(mask, spacing) - depth_below_surface(~mask, spacing)
        smooth = smoothed_depth(mask, spacing, sigma_mm=sigma)
        plain = ndimage.gaussian_filter(raw, sigma / spacing)
        raw_error, error = (raw - truth)[band], (smooth - truth)[band]
        # measured: rms 0.09 against 0.21-0.24 mm raw; mean -0.05 to -0.06 mm against
        # -0.16 to -0.20 for the plain Gaussian (sigma^2 / a = 0.16-0.19)
        assert np.sqrt((error**2).mean()) < 0.6 * np.sqrt((raw_error**2).mean())
        assert abs(error.mean()) < min(0.1, 0.5 * abs((plain - truth)[band].mean()))
        assert smooth[0, 0, 0] == -np.inf  # beyond the box of the mask plus 4 sigma


def test_a_sheet_thinner_than_the_depth_smoothing_reads_the_raw_depth(caplog):
    """A 3-voxel plate has no voxel deeper than 1 mm once its depth is smoothed over 1.5 mm:
    the raw depth is used instead, with a warning, and f is that of surface_smoothing = 0."""
    plate = np.pad(np.ones((20, 20, 3), dtype=bool), 10)
    with caplog.at_level("WARNING", logger="bladder4d"):
        field = geodesic_field(plate, np.eye(4), **P)
    assert "thinner than the depth smoothing" in caplog.text
    raw = geodesic_field(plate, np.eye(4), **dict(P, surface_smoothing=0.0))
    points = np.array([[19.5, 19.5, 11.0], [15.0, 22.0, 10.5]])
    assert np.array_equal(field.sample(points)["geodesic"], raw.sample(points)["geodesic"])


def test_ball_feature_with_the_papers_cross_erosion():
    a, n = 20.0, 80
    mask = ball(n, a)
    field = geodesic_field(mask, np.eye(4), **dict(P, erosion="cross", erosion_iterations=1))
    f = field.sample(_sphere_points(400, a - 0.5, (n - 1) / 2))["geodesic"]
    r_in = np.cbrt(_eroded(mask).sum() * 3 / (4 * np.pi))  # the eroded ball's radius
    # measured 1.2 % above: the staircase of the eroded set, smoothed (docs/accuracy.md)
    assert f.mean() == pytest.approx(field.radius / (field.radius - r_in), rel=0.015)


def test_upwind_table_matches_a_numpy_reference():
    from bladder4d.features.lengths import upwind_table
    rng = np.random.default_rng(1)
    h = rng.random((9, 10, 11))
    region = np.zeros(h.shape, dtype=bool)
    region[1:-1, 1:-1, 1:-1] = rng.random((7, 8, 9)) < 0.7
    spacing = (1.0, 0.8, 1.5)
    for lower in (True, False):
        flat, nbrs, wts = upwind_table(h, region, spacing, lower)
        idx = np.argwhere(region)
        assert np.array_equal(flat, np.ravel_multi_index(idx.T, h.shape))
        grads, expect_nbrs = [], []
        for d in range(3):
            step = np.eye(3, dtype=int)[d]
            plus, minus = h[tuple((idx + step).T)], h[tuple((idx - step).T)]
            side = np.where((minus < plus) == lower, -1, 1)
            expect_nbrs.append(np.ravel_multi_index((idx + side[:, None] * step).T, h.shape))
            upwind = np.where(side < 0, minus, plus)
            strictly = upwind < h[region] if lower else upwind > h[region]
            grads.append((np.abs(plus - minus) / (2 * spacing[d]), strictly))
        norm = np.sqrt(sum(g**2 for g, _ in grads))
        expect_wts = [np.where(s, g / norm / spacing[d], 0) for d, (g, s) in enumerate(grads)]
        assert np.array_equal(nbrs, np.array(expect_nbrs))
        assert np.allclose(wts, np.array(expect_wts), rtol=1e-12, atol=0)


def test_one_sort_of_h_serves_the_smaller_region_of_l0():
    """The order of L0's region taken from the sort of L1's larger region is an increasing-h
    order, and the ordered solve gives the same lengths with it as with its own sort."""
    from bladder4d.features.lengths import ordered_solve, sub_order, upwind_table
    rng = np.random.default_rng(2)
    h = rng.random((12, 13, 14))
    region = np.zeros(h.shape, dtype=bool)
    region[1:-1, 1:-1, 1:-1] = rng.random((10, 11, 12)) < 0.8
    part = region & (h < 0.6)
    flat = np.flatnonzero(region)
    order = sub_order(np.argsort(h.ravel()[flat]), part.ravel()[flat])
    values = h.ravel()[np.flatnonzero(part)]
    assert np.array_equal(values[order], np.sort(values))
    start = np.where(region, 0.0, rng.random(h.shape))
    table = upwind_table(h, part, (1.0, 0.8, 1.5), True)
    assert np.array_equal(ordered_solve(start, h, *table, True, order),
                          ordered_solve(start, h, *table, True))


def test_radix_order_of_float32_values_is_increasing():
    """The two-pass radix order of float32 values sorts them as np.sort does, negatives,
    signed zeros, ties and subnormals included; float64 values fall back to np.argsort."""
    from bladder4d.features.lengths import increasing_order

    rng = np.random.default_rng(4)
    values = np.concatenate([rng.normal(0, 1e3, 5000), rng.random(3000) * 1e-3,
                             [0.0, -0.0, 1e-42, -1e-42, 1e4, 1e4, -3.5, -3.5]])
    values = rng.permutation(values)
    for dtype in (np.float32, np.float64):
        v = values.astype(dtype)
        order = increasing_order(v)
        assert np.array_equal(np.sort(order), np.arange(len(v)))  # a permutation
        assert np.array_equal(v[order], np.sort(v))


def test_the_compiled_passes_work_without_a_writable_cache(monkeypatch):
    import numba.core.caching

    from bladder4d.features import lengths

    # no cache locator at all: what numba meets with a read-only install and home
    monkeypatch.setattr(numba.core.caching.CacheImpl, "_locator_classes", [])
    with pytest.raises(RuntimeError, match="no locator"):
        numba.njit(cache=True)(lambda x: x + 1)
    add_one = lengths._compiled(lambda x: x + 1)
    assert add_one(1) == 2


def test_ordered_solve_equals_relaxation():
    mask = _ellipsoid_mask(40, (13.0, 9.0, 7.0))
    ordered = geodesic_field(mask, np.eye(4), **dict(P, dtype="float64"))
    relaxed = geodesic_field(mask, np.eye(4), **dict(P, dtype="float64",
                                                   length_solver="relaxation",
                                                   length_tolerance_mm=1e-9))
    defined = np.isfinite(ordered.thickness)
    assert relaxed.diagnostics["l0_sweeps"] > 10  # relaxation really iterated
    assert np.abs(ordered.thickness[defined] - relaxed.thickness[defined]).max() < 1e-6
    assert np.array_equal(defined, np.isfinite(relaxed.thickness))


def _eroded(mask):
    from scipy import ndimage

    return ndimage.binary_erosion(mask, ndimage.generate_binary_structure(3, 1))


def test_dynpelvis_sphere_feature_is_uniform():
    from bladder4d.io import open_sequence

    seq = open_sequence(shared_file("dynpelvis/sphere_example.nii.gz"))
    mask = seq.frame(0)
    field = geodesic_field(mask, seq.affine, **P)
    v, t = mask_surface(mask, seq.affine, 0.5)
    mesh, _ = quad_remesh(v, t, vertices=342)
    f = field.sample(mesh.vertices)["geodesic"]
    assert f.std() / f.mean() <= 0.005  # measured 0.43 % (0.45 % with the raw depth)
    cross = geodesic_field(mask, seq.affine, **dict(P, erosion="cross", erosion_iterations=1))
    fc = cross.sample(mesh.vertices)["geodesic"]
    assert fc.std() / fc.mean() <= 0.008  # the paper's cross: measured 0.64 %


def _ellipsoid_mask(n, axes, rotation=None, scale=1.0):
    g = np.indices((n, n, n)).reshape(3, -1).T.astype(float) - (n - 1) / 2
    if rotation is not None:
        g = g @ rotation.as_matrix()  # points in the shape's own frame
    inside = ((g / (np.asarray(axes) * scale)) ** 2).sum(1) <= 1
    return inside.reshape(n, n, n)


def test_rotation_and_scale_invariance():
    axes = (22.0, 13.0, 10.0)
    rot = Rotation.from_euler("xyz", [0.5, -0.3, 0.8])
    n = 96
    base = _ellipsoid_mask(n, axes)
    turned = _ellipsoid_mask(n, axes, rot)
    u = np.random.default_rng(2).normal(size=(300, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    pts = u * np.asarray(axes) * 0.97  # surface points in the shape frame
    centre = (n - 1) / 2
    f0 = geodesic_field(base, np.eye(4), **P).sample(pts + centre)["geodesic"]
    f1 = geodesic_field(turned, np.eye(4), **P).sample(rot.apply(pts) + centre)["geodesic"]
    assert np.corrcoef(f0, f1)[0, 1] >= 0.99
    # x2 at the same voxel size: with an erosion proportional to l the feature is scale-free
    relative = dict(P, erosion_fraction=0.05)
    small = _ellipsoid_mask(48, axes, scale=0.5)
    big = _ellipsoid_mask(96, axes)
    fs = geodesic_field(small, np.eye(4), **relative).sample(pts * 0.5 + 23.5)["geodesic"]
    fb = geodesic_field(big, np.eye(4), **relative).sample(pts + centre)["geodesic"]
    # pointwise: measured 0.99 % (the small one has semi-axes of 5 to 11 voxels)
    assert np.abs(fb - fs).mean() / fb.mean() <= 0.015
    assert abs(fb.mean() - fs.mean()) / fb.mean() <= 0.005  # measured 0.08 %
    # x2 through the affine (2 mm voxels, same grid): f is the same shape feature
    scaled = geodesic_field(small, np.diag([2.0, 2.0, 2.0, 1.0]), **dict(P, erosion_depth_mm=2.0))
    fa = scaled.sample(pts + 47.0)["geodesic"]
    f_small = geodesic_field(small, np.eye(4), **P).sample(pts * 0.5 + 23.5)["geodesic"]
    assert np.abs(fa - f_small).max() / f_small.mean() <= 1e-6


def test_convex_parts_score_higher_than_concave_parts():
    n, a = 80, 20.0
    c = (n - 1) / 2
    mask = ball(n, a)
    mask |= ball(n, 6.0, (c, c, c + a))          # a bump on top
    mask &= ~ball(n, 6.0, (c, c, c - a))         # a dent at the bottom
    field = geodesic_field(mask, np.eye(4), **P)
    top = field.sample(np.array([[c, c, c + a + 5.5]]))["geodesic"][0]
    bottom = field.sample(np.array([[c, c, c - a + 5.5]]))["geodesic"][0]
    assert top > bottom


def test_covariance_features_match_a_numpy_reference():
    pts = np.random.default_rng(3).normal(size=(60, 3)) * [3.0, 2.0, 1.0]
    feats = covariance_features(pts, 4)
    for i, p in enumerate(pts):
        order = np.argsort(np.linalg.norm(pts - p, axis=1))[:4]
        nb = pts[order]
        cov = (nb - nb.mean(0)).T @ (nb - nb.mean(0)) / 4
        l1, l2, l3 = np.sort(np.linalg.eigvals(cov).real)
        l1 = max(l1, 0.0)
        ref = {"anisotropy": (l3 - l1) / l3, "omnivariance": np.cbrt(l1 * l2 * l3),
               "linearity": (l3 - l2) / l3, "planarity": (l2 - l1) / l3,
               "sphericity": l1 / l3, "curvature": l1 / (l1 + l2 + l3)}
        for name, value in ref.items():
            assert feats[name][i] == pytest.approx(value, abs=1e-10), name
    assert covariance_eigenvalues(pts, 4).shape == (60, 3)


def test_strain_of_a_uniform_stretch():
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    mesh = QuadMesh(v, np.array([[0, 1, 2, 3]]))
    out = strain(mesh, v * 1.1)
    assert np.allclose(out["strain"], (1.1**2 - 1) / 2)
    assert np.allclose(out["area_ratio"], 1.21)
    assert np.allclose(out["elongation"], 1.1)


def test_previous_frame_warm_start_saves_iterations_not_accuracy():
    first = _ellipsoid_mask(56, (18.0, 12.0, 9.0))
    moved = np.roll(_ellipsoid_mask(56, (18.3, 12.1, 9.0)), 1, axis=0)
    previous = geodesic_field(first, np.eye(4), **P)
    warm = geodesic_field(moved, np.eye(4), **P, previous=previous)
    cold = geodesic_field(moved, np.eye(4), **P)
    assert warm.diagnostics["laplace_iterations"] < cold.diagnostics["laplace_iterations"]
    assert warm.diagnostics["laplace_residual"] < P["laplace_tolerance"]
    defined = np.isfinite(cold.thickness) & np.isfinite(warm.thickness)
    assert defined.sum() >= 0.99 * np.isfinite(cold.thickness).sum()
    # both converged to the tolerance: G agrees to a small fraction of a voxel
    assert np.abs(warm.thickness[defined] - cold.thickness[defined]).max() < 0.05


def test_a_second_component_is_dropped_with_a_warning(caplog):
    n, a = 64, 14.0
    single = ball(n, a, (30, 31.5, 31.5))
    pair = single | ball(n, 4.0, (55, 31.5, 31.5))
    pts = _sphere_points(100, a - 0.5, np.array([30, 31.5, 31.5]))
    with caplog.at_level("WARNING", logger="bladder4d"):
        f_pair = geodesic_field(pair, np.eye(4), **P, name="pair").sample(pts)["geodesic"]
    assert "largest of 2 components" in caplog.text
    f_single = geodesic_field(single, np.eye(4), **P).sample(pts)["geodesic"]
    assert np.allclose(f_pair, f_single)


def test_principal_axis_length_from_projections_equals_a_pca_of_the_points():
    from bladder4d.features.geodesic import principal_axis_length

    mask = np.random.default_rng(0).random((30, 40, 25)) > 0.7
    affine = np.array([[0.9, 0.1, 0, 3], [0, 1.2, 0.2, -5], [0.1, 0, 1.5, 2], [0, 0, 0, 1.0]])
    length, centroid = principal_axis_length(mask, affine)
    world = np.argwhere(mask) @ affine[:3, :3].T + affine[:3, 3]
    cov = np.cov((world - world.mean(0)).T, bias=True)
    assert length == pytest.approx(2 * np.sqrt(5 * np.linalg.eigvalsh(cov)[-1]), rel=1e-12)
    assert np.allclose(centroid, world.mean(0), atol=1e-10)


def test_a_walls_features_are_those_of_the_organ_it_bounds(tmp_path):
    """A mesh made from a wall around a lumen has the lumen filled; the feature stage fills
    every frame the same way, so that the feature is that of the organ the mesh bounds."""
    import nibabel as nib

    from bladder4d import pipeline
    from bladder4d.io import read_stage
    from bladder4d.mesh.topology import fill_lumen
    from tests.test_mesh import _porous_shell

    wall, _ = _porous_shell()
    affine = np.diag([1.0, -1.0, 1.5, 1.0])
    nib.save(nib.Nifti1Image(wall.astype(np.uint8), affine), str(tmp_path / "wall.nii.gz"))
    cfg = config.load()
    pipeline.mesh_stage(tmp_path / "wall.nii.gz", tmp_path / "mesh.h5", cfg, 0, None, None)
    pipeline.feature_stage(tmp_path / "wall.nii.gz", tmp_path / "f.h5", cfg, None,
                           tmp_path / "mesh.h5", None, None, None, progress=False)
    stored = read_stage(tmp_path / "f.h5", "features")
    points = stored["vertices"][0]
    params = config.feature_options(cfg)
    radius = json.loads(read_stage(tmp_path / "mesh.h5", "mesh").attrs["quality"])[
        "topology_repair"]["radius_mm"]
    organ = fill_lumen(wall, affine, radius)
    assert organ.sum() > 1.5 * wall.sum()
    expected = geodesic_field(organ, affine, **params).sample(points)["geodesic"]
    assert np.allclose(stored["geodesic"][0], expected, rtol=1e-5)
    assert stored["mask_volume"][0] == organ.sum() * 1.5
    raw = geodesic_field(wall, affine, **params).sample(points)["geodesic"]
    assert np.abs(raw - expected).mean() > 0.1 * expected.mean()  # the wall alone differs


def test_the_finer_grid_interpolates_as_map_coordinates():
    """Axis by axis linear interpolation equals scipy's multilinear map_coordinates (order 1,
    edges held) at the finer centres, on one and on two split axes."""
    from scipy import ndimage

    from bladder4d.mesh.surface import _linear_along

    values = np.random.default_rng(5).normal(size=(7, 5, 6))
    for split in ((1, 1, 3), (1, 4, 3)):
        axes = [(np.arange(n * k) + 0.5) / k - 0.5
                for n, k in zip(values.shape, split, strict=True)]
        grid = np.broadcast_arrays(*np.meshgrid(*axes, indexing="ij", sparse=True))
        expected = ndimage.map_coordinates(values, grid, order=1, mode="nearest")
        out = values
        for axis, k in enumerate(split):
            if k > 1:
                out = _linear_along(out, axis, k)
        assert np.allclose(out, expected, atol=1e-12)


def test_features_of_a_mesh_are_computed_against_the_frame_it_was_made_from(phantom_files,
                                                                           tmp_path, caplog):
    """`mesh --frame K` then `feature -m`: the features are those of frame K at the mesh's
    vertices, and the file says frame K."""
    from bladder4d import pipeline
    from bladder4d.io import open_sequence, read_stage

    seq_path, _, cfg = phantom_files
    pipeline.mesh_stage(seq_path, tmp_path / "m.h5", cfg, 3, None, None)
    assert list(read_stage(tmp_path / "m.h5", "mesh")["frames"]) == [3]
    pipeline.feature_stage(seq_path, tmp_path / "f.h5", cfg, None, tmp_path / "m.h5", None,
                           None, None, progress=False)
    stored = read_stage(tmp_path / "f.h5", "features")
    assert list(stored["frames"]) == [3]
    seq = open_sequence(seq_path)
    vertices = read_stage(tmp_path / "m.h5", "mesh")["vertices"]
    expected = geodesic_field(seq.frame(3), seq.affine, **config.feature_options(cfg)).sample(
        vertices)["geodesic"]
    assert np.allclose(stored["geodesic"][0], expected, rtol=1e-6)
    other = geodesic_field(seq.frame(0), seq.affine, **config.feature_options(cfg)).sample(
        vertices)["geodesic"]
    assert np.abs(other - expected).max() > 1e-3  # frame 0 would have given other values
    with caplog.at_level("WARNING", logger="bladder4d"):  # tracking from frame 0 says so
        pipeline.track_stage(seq_path, tmp_path / "t.h5", cfg, tmp_path / "m.h5", "3:5", None,
                             False, False)
        assert "made from frame" not in caplog.text  # from its own frame: no warning
        pipeline.track_stage(seq_path, tmp_path / "t0.h5", cfg, tmp_path / "m.h5", "0:2",
                             None, False, False)
    assert "made from frame 3, but the tracking starts at frame 0" in caplog.text


def _ball_on_grid(a: float, spacing):
    """A ball of radius ``a`` mm on a grid of ``spacing`` (3,) mm: (mask, affine)."""
    from scripts.bench_feature_slices import ball_on_grid

    return ball_on_grid(a, np.asarray(spacing, dtype=np.float64))


def test_the_resampled_grid_keeps_the_surface_on_one_lattice():
    from bladder4d.io.nifti import apply_affine, voxel_sizes
    from bladder4d.mesh.surface import finer_grid, lattice_index, lattice_steps, resampled_grid

    a = 12.3
    # merged in plane, thick slices split (4 -> 2 mm: no finer than 1.5); merged everywhere
    # by 2.5 (a lattice point in two on the image's voxel faces) and by 2 (the image's voxels)
    for spacing, voxel, expected, within in (([0.6, 0.6, 4.0], 1.5, [1.5, 1.5, 2.0], 1.0),
                                             ([0.5, 0.5, 0.5], 1.25, [1.25] * 3, 0.5),
                                             ([1.0, 1.0, 1.0], 2.0, [2.0] * 3, 0.0)):
        mask, affine = _ball_on_grid(a, spacing)
        steps = lattice_steps(voxel_sizes(affine), voxel, 2.0)
        assert np.allclose(steps * spacing, expected)
        out, out_affine = resampled_grid(mask, affine, voxel_mm=voxel)
        assert np.allclose(voxel_sizes(out_affine), expected)
        # against the ball itself at the lattice's points: wrong only near its surface (the
        # image's own staircase) ...
        depth = a - np.linalg.norm(apply_affine(out_affine, np.indices(out.shape).reshape(
            3, -1).T), axis=1).reshape(out.shape)
        assert np.abs(depth[out != (depth > 0)]).max(initial=0.0) <= within
        # ... and the image's organ neither shrunk nor grown (its thick slices interpolated as
        # finer_grid does, which itself cuts 4 % off this ball's poles on 4 mm slices)
        fine, fine_affine = finer_grid(mask, affine)
        assert out.sum() * np.prod(expected) == pytest.approx(
            fine.sum() * np.prod(voxel_sizes(fine_affine)), rel=0.02)
        # the same organ in a larger image, shifted by whole image voxels: its grid lies on the
        # same lattice, so its voxel 0 is a lattice point of the first grid's
        shifted = np.zeros(np.array(mask.shape) + 7, dtype=bool)
        shifted[5:5 + mask.shape[0], 3:3 + mask.shape[1], 2:2 + mask.shape[2]] = mask
        moved, moved_affine = resampled_grid(shifted, affine, voxel_mm=voxel)
        m = lattice_index(affine, moved_affine)
        phase = np.where(steps > 1, 0.0, 0.5)  # merged axes start on the image's centres
        assert np.allclose(apply_affine(affine, (m + phase) * steps - phase), moved_affine[:3, 3])
        assert (lattice_index(affine, out_affine) != m).any()  # on another part of it


def test_a_large_organ_is_solved_on_a_bounded_grid():
    # a 20 mm ball on 0.5 mm voxels: its sphere (R = 32 mm) is 128 voxels across; bounded to
    # 64, the working voxel is 1 mm and f keeps the analytic value R / (R - a + e)
    a = 20.0
    mask, affine = _ball_on_grid(a, [0.5, 0.5, 0.5])
    points = _sphere_points(400, a - 0.5, 0.0)
    free = geodesic_field(mask, affine, **{**P, "max_cells": 0})
    bounded = geodesic_field(mask, affine, **{**P, "max_cells": 64})
    assert free.diagnostics["working_voxel_mm"] == 0.5
    assert bounded.diagnostics["working_voxel_mm"] == pytest.approx(2 * free.radius / 64,
                                                                    rel=1e-6)
    assert max(bounded.diagnostics["grid"]) <= 64 + 2 * 2 + 3 * 2 + 1  # the sphere, margins
    a_digital = np.cbrt(mask.sum() * 0.125 * 3 / (4 * np.pi))
    for field in (free, bounded):
        f = field.sample(points)["geodesic"]
        expected = field.radius / (field.radius - a_digital + P["erosion_depth_mm"])
        assert f.mean() == pytest.approx(expected, rel=0.005)
        assert f.std() / f.mean() <= 0.01
    assert bounded.radius == pytest.approx(free.radius, rel=0.005)
    with pytest.raises(BadInput, match="max_cells"):
        geodesic_field(mask, affine, **{**P, "max_cells": 16})


@pytest.mark.parametrize("spacing, voxel", [([1.0, 1.0, 3.0], None), ([0.5, 0.5, 0.5], 1.0)])
def test_a_frame_like_the_last_starts_from_its_solution_on_the_lattice(spacing, voxel):
    # thick slices split, or fine voxels merged: the last frame's h is placed on the lattice
    # both grids share, so the same organ needs no iterations even where a speck elsewhere in
    # the frame (dropped) moves the mask's bounding box and so the resampled grid's start
    mask, affine = _ball_on_grid(12.0, spacing)
    speck = mask.copy()
    speck[1, 1, 1] = True
    first = geodesic_field(mask, affine, **P, working_voxel_mm=voxel)
    again = geodesic_field(speck, affine, **P, working_voxel_mm=voxel, previous=first)
    assert first.diagnostics["laplace_iterations"] > 0
    assert again.diagnostics["laplace_iterations"] == 0
    assert np.array_equal(np.isfinite(again.thickness), np.isfinite(first.thickness))


def test_a_bounded_feature_stage_solves_every_frame_on_one_lattice(tracked, tmp_path):
    """With the bound in force, the working voxel is sized on the first tracked frame for
    every frame and any --frames: a part of the sequence gets the numbers of the whole."""
    import copy

    from bladder4d import pipeline
    from bladder4d.features.geodesic import working_voxel
    from bladder4d.io import open_sequence, read_stage

    out, _, seq_path, _, cfg = tracked
    bounded = copy.deepcopy(cfg)
    bounded["feature"]["max_cells"] = 32
    for name, frames in (("all.h5", None), ("part.h5", "5:8")):
        pipeline.feature_stage(seq_path, tmp_path / name, bounded, out / "track.h5", None,
                               None, frames, None, progress=False, workers=1)
    whole, part = (read_stage(tmp_path / n, "features") for n in ("all.h5", "part.h5"))
    seq = open_sequence(seq_path)
    sized = [working_voxel(seq.frame(t), seq.affine, radius_factor=0.8, max_cells=32)
             for t in (0, 5)]
    assert sized[0] > seq.spacing.max() and sized[0] != pytest.approx(sized[1], rel=1e-4)
    for stored in (whole, part):
        assert stored.attrs["working_voxel_mm"] == pytest.approx(sized[0])
        assert np.allclose(stored["diagnostics/working_voxel_mm"], sized[0])
    assert list(part["frames"]) == [5, 6, 7]
    # the same lattice: equal to the Laplace tolerance (part's frame 5 starts cold)
    assert np.allclose(part["geodesic"], whole["geodesic"][5:8], rtol=2e-3)
    # the report says the feature was solved on coarser voxels than the image's
    pipeline.correlate_stage([tmp_path / "all.h5"], tmp_path / "c", "geodesic", 0, 1)
    text = (tmp_path / "c" / "report.html").read_text()
    assert "Working grid of the feature" in text and "at most 32 voxels across" in text


def test_a_bounded_grid_reads_the_organ_from_the_image_wherever_its_lattice_falls():
    """A large organ on a bounded working grid gives the same f whichever way the coarser
    lattice falls on it: the organ one or two image voxels further along (its world place
    unchanged) moves f by at most 1 % and 0.2 % rms. The principal axes and S_in's depth are
    read from the image's finer voxels; read from the lattice's mask, f moved by up to 1.5 %
    here."""
    from bladder4d.mesh import mask_surface

    spacing = 0.5
    g = (np.indices((100, 100, 100)).astype(float) - 49.7) * spacing
    bulge = np.exp(-((g[0] - 14) ** 2 + g[1] ** 2 + (g[2] - 6) ** 2) / 20)
    organ = np.sqrt((g[0] / 18) ** 2 + (g[1] / 12) ** 2 + (g[2] / 10) ** 2) <= 1 - 0.05 * bulge
    affine = np.diag([spacing] * 3 + [1.0])
    points = mask_surface(organ, affine)[0][::40]
    f = []
    for k in range(3):
        shifted = affine.copy()
        shifted[:3, 3] -= k * spacing
        field = geodesic_field(np.pad(organ, ((k, 0), (k, 0), (k, 0))), shifted,
                               **{**P, "max_cells": 64})
        assert field.diagnostics["working_voxel_mm"] > 1.7 * spacing  # merged
        f.append(field.sample(points)["geodesic"])
    for moved in f[1:]:
        change = moved / f[0] - 1
        assert np.abs(change).max() < 0.01 and change.std() < 0.002
