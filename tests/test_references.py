"""The numerical cores against analytic solutions and independent implementations (scipy,
trimesh, numpy), and the code paths the defaults do not take."""

import numpy as np
import pytest
import torch
import trimesh
from scipy import sparse
from scipy.sparse.linalg import spsolve
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

import bladder4d
from bladder4d import config
from bladder4d.features import geodesic_field
from bladder4d.features.geodesic import thickness_between
from bladder4d.features.laplace import solve_laplace
from bladder4d.features.lengths import upwind_table
from bladder4d.geometry import TriangleSurface
from bladder4d.mesh import QuadMesh, inverted_faces
from bladder4d.tracking.sequence import contour_tolerance
from tests.conftest import cube
from tests.test_api import moving_ellipsoid

FEATURE = config.feature_options(config.defaults())


def spheres(n: int, spacing, r1: float, r2: float):
    """Distance (mm) of each voxel centre of an n^3 grid of ``spacing`` from its centre."""
    spacing = np.asarray(spacing, dtype=np.float64)
    g = np.indices((n, n, n)).astype(float) - (n - 1) / 2
    return np.sqrt(((g * spacing.reshape(3, 1, 1, 1)) ** 2).sum(0))


def harmonic(r, r1, r2):
    """The exact h between concentric spheres, 0 at r1 and 1 at r2."""
    return (1 / r1 - 1 / r) / (1 / r1 - 1 / r2)


@pytest.mark.parametrize("method", ["multigrid", "cg"])
def test_laplace_converges_to_the_analytic_solution_at_second_order(method):
    # the fixed voxels hold the exact h (no staircase): what remains is the 7-point stencil's
    # truncation error, O(dx^2): halving the voxels divides the error by about 4
    errors = []
    for n, scale in ((49, 0.5), (97, 0.25)):
        spacing = np.array([1.0, 1.0, 1.5]) * scale
        r = spheres(n, spacing, 0, 0)
        r1, r2 = 4.0, 15.0
        fixed = (r <= r1) | (r >= r2)
        fixed[[0, -1]] = fixed[:, [0, -1]] = fixed[:, :, [0, -1]] = True
        exact = harmonic(np.maximum(r, 0.5), r1, r2)
        result = solve_laplace(torch.as_tensor(fixed), torch.as_tensor(exact), spacing,
                               torch.zeros(fixed.shape, dtype=torch.float64), 1e-12, 20000,
                               method)
        free = ~fixed
        errors.append(np.abs(result.h.numpy()[free] - exact[free]).max())
    assert errors[0] < 0.005  # of the unit range, at 0.5 x 0.5 x 0.75 mm
    assert 3.0 < errors[0] / errors[1] < 5.0


def test_every_laplace_solver_equals_a_sparse_direct_solve_on_anisotropic_voxels():
    rng = np.random.default_rng(0)
    n, spacing = 17, np.array([0.8, 1.0, 1.7])
    fixed = rng.random((n, n, n)) < 0.15
    fixed[[0, -1]] = fixed[:, [0, -1]] = fixed[:, :, [0, -1]] = True
    values = np.where(fixed, rng.random((n, n, n)), 0.0)
    # the 7-point Laplacian assembled independently: sum_d (h[+d] - 2h + h[-d]) / s_d^2 = 0
    index = np.arange(n**3).reshape(n, n, n)
    rows, cols, data = [], [], []
    free = ~fixed
    for d in range(3):
        for step in (1, -1):
            here = np.roll(index, -step, axis=d)  # the neighbour's index
            inside = free.copy()
            rows.append(index[inside])
            cols.append(here[inside])
            data.append(np.full(inside.sum(), 1 / spacing[d] ** 2))
    rows, cols, data = map(np.concatenate, (rows, cols, data))
    diag = -np.sum(2 / spacing**2)
    a = sparse.coo_matrix((data, (rows, cols)), shape=(n**3, n**3)).tocsr()
    a = a + sparse.diags(np.where(free.ravel(), diag, 1.0))
    a = a.tolil()
    a[np.flatnonzero(fixed), :] = 0
    a[np.flatnonzero(fixed), np.flatnonzero(fixed)] = 1.0
    b = np.where(fixed, values, 0.0).ravel()
    reference = spsolve(a.tocsr(), b).reshape(n, n, n)
    for method, tol in (("multigrid", 1e-12), ("cg", 1e-12), ("jacobi", 1e-10)):
        result = solve_laplace(torch.as_tensor(fixed), torch.as_tensor(values), spacing,
                               torch.zeros((n, n, n), dtype=torch.float64), tol, 200000,
                               method)
        assert np.abs(result.h.numpy() - reference).max() < 1e-6, method


@pytest.mark.parametrize("spacing", [(1.0, 1.0, 1.0), (1.0, 1.0, 1.5)])
def test_lengths_between_concentric_spheres_pointwise(spacing):
    # first-order upwind differences: each length is within one grid step everywhere, and
    # G within a third of one on average
    n = 64
    r = spheres(n, spacing, 0, 0)
    r1, r2 = n * 0.15, n * 0.42
    inner, outside = r <= r1, r >= r2
    fixed = inner | outside
    fixed[[0, -1]] = fixed[:, [0, -1]] = fixed[:, :, [0, -1]] = True
    guess = np.clip((r - r1) / (r2 - r1), 0, 1) * 1e4
    g, l0, l1, _ = thickness_between(
        inner, fixed, np.where(inner, 0.0, 1e4), guess=guess, l0_start=r - r1,
        l1_start=r2 - r, spacing_mm=spacing, dtype="float64", laplace_tolerance=1e-8)
    shell, step = ~fixed, max(spacing)
    assert np.abs(l0[shell] - (r - r1)[shell]).max() <= step
    assert np.abs(l1[shell] - (r2 - r)[shell]).max() <= step
    assert np.abs(g[shell] - (r2 - r1)).max() <= step
    assert np.abs(g[shell] - (r2 - r1)).mean() <= step / 3


def test_the_upwind_table_does_not_depend_on_the_memory_layout():
    rng = np.random.default_rng(2)
    h = rng.random((9, 10, 11))
    region = np.zeros(h.shape, dtype=bool)
    region[1:-1, 1:-1, 1:-1] = rng.random((7, 8, 9)) < 0.7
    for lower in (True, False):
        c_order = upwind_table(h, region, (1.0, 0.8, 1.5), lower)
        f_order = upwind_table(np.asfortranarray(h), region, (1.0, 0.8, 1.5), lower)
        for a, b in zip(c_order, f_order, strict=True):
            assert np.array_equal(a, b)


def test_the_feature_on_an_oblique_grid_matches_the_analytic_value():
    # a ball rasterised on voxels of 1 x 1.2 x 1.5 mm turned 30 degrees about (1, 2, 3)
    a = 18.0
    turn = Rotation.from_rotvec(np.radians(30) * np.array([1, 2, 3]) / np.sqrt(14))
    linear = turn.as_matrix() @ np.diag([1.0, 1.2, 1.5])
    n = np.ceil(2 * 1.7 * a / np.array([1.0, 1.2, 1.5])).astype(int) + 4
    affine = np.eye(4)
    affine[:3, :3] = linear
    affine[:3, 3] = -linear @ ((n - 1) / 2)
    ijk = np.indices(tuple(n)).reshape(3, -1).T
    mask = (np.linalg.norm(ijk @ linear.T + affine[:3, 3], axis=1) <= a).reshape(tuple(n))
    field = geodesic_field(mask, affine, **FEATURE)
    u = np.random.default_rng(3).normal(size=(400, 3))
    points = u / np.linalg.norm(u, axis=1, keepdims=True) * (a - 0.5)
    f = field.sample(points)["geodesic"]
    a_digital = np.cbrt(mask.sum() * np.prod([1.0, 1.2, 1.5]) * 3 / (4 * np.pi))
    expected = field.radius / (field.radius - a_digital + FEATURE["erosion_depth_mm"])
    assert np.linalg.norm(field.centre) < 0.2  # the centroid, mapped through the affine
    assert f.mean() == pytest.approx(expected, rel=0.01)
    assert f.std() / f.mean() < 0.02
    # pointwise: G is within one grid step of the truth (first-order upwind lengths), so f
    # within (largest voxel side) / G of its value (measured 5.3 % against 12.7 % here)
    thickness = field.radius / expected
    assert np.abs(f - expected).max() / expected <= 1.5 / thickness


def test_closed_manifold_means_one_fan_at_every_vertex():
    v, f = cube()
    assert QuadMesh(v, f).is_closed_manifold and QuadMesh(v, f).signed_volume == 1.0
    # a second cube touching the first at one vertex: every edge has two faces, but the
    # shared vertex has two fans
    v2, f2 = cube((1.0, 1.0, 1.0))
    faces = np.where(f2 == 0, 6, f2 + 7)
    two = QuadMesh(np.concatenate([v, v2[1:]]), np.concatenate([f, faces]))
    assert (two.edge_face_counts == 2).all() and not two.is_closed_manifold
    flipped = f.copy()
    flipped[0] = flipped[0, ::-1]
    assert not QuadMesh(v, flipped).is_closed_manifold
    assert not QuadMesh(np.concatenate([v, [[5.0, 5, 5]]]), f).is_closed_manifold


def test_inverted_faces_are_the_quads_a_vertex_folded_over():
    masks, affine = moving_ellipsoid([[0.0, 0.0, 0.0]])
    mesh, _ = bladder4d.mesh_mask(masks[..., 0], affine, vertices=150)
    assert len(inverted_faces(mesh, mesh.vertices)) == 0
    assert len(inverted_faces(mesh, mesh.vertices * 1.3 + 2.0)) == 0  # similarity: none
    k = int(np.argmax(mesh.vertices[:, 2]))
    quad = int(np.flatnonzero((mesh.faces == k).any(1))[0])
    corners = np.roll(mesh.faces[quad], -int(np.flatnonzero(mesh.faces[quad] == k)[0]))
    moved = mesh.vertices.copy()
    # a dimple is no fold: pushed along its normal, the quads keep their side
    moved[k] -= 4.0 * mesh.vertex_normals[k]
    assert len(inverted_faces(mesh, moved)) == 0
    # across its quad's diagonal, beyond the opposite corner: that quad turns over, and only
    # quads of the moved vertex can
    opposite = mesh.vertices[corners[2]]
    moved[k] = opposite + 0.5 * (opposite - mesh.vertices[k])
    folded = set(inverted_faces(mesh, moved).tolist())
    assert quad in folded and folded <= set(np.flatnonzero((mesh.faces == k).any(1)).tolist())


def test_closest_points_equal_a_brute_force_search_with_trimesh():
    sphere = trimesh.creation.icosphere(3, radius=10.0)
    surface = TriangleSurface(sphere.vertices, sphere.faces)
    rng = np.random.default_rng(4)
    points = sphere.vertices[rng.integers(0, len(sphere.vertices), 300)]
    points = points + rng.normal(size=points.shape) * 0.8  # near the surface, both sides
    corners = sphere.vertices[sphere.faces]
    every = trimesh.triangles.closest_point(
        np.repeat(corners[None], len(points), 0).reshape(-1, 3, 3),
        np.repeat(points, len(corners), 0))
    brute = np.linalg.norm(every.reshape(len(points), len(corners), 3) - points[:, None],
                           axis=-1).min(1)
    assert np.abs(surface.distance(points) - brute).max() < 1e-9


def _targets(shift):
    from tests.test_tracking import _sphere_targets

    return _sphere_targets(shift=shift)


@pytest.mark.parametrize("attachment", ["varifold", "pointcloud", "chamfer"])
def test_every_attachment_brings_a_shifted_sphere_onto_its_target(attachment):
    from bladder4d.tracking.register import register

    (source, target), controls = _targets((2.0, -1.5, 1.0))
    shift = torch.tensor([2.0, -1.5, 1.0], dtype=torch.float64)
    result = register(source, target, controls=controls, attachment=attachment)
    radius = controls.norm(dim=1)  # the points lie on the source sphere, centred at 0
    off_surface = ((result.points - shift).norm(dim=1) - radius).abs()
    assert off_surface.mean() < 0.5  # on the target contour, within half a voxel
    rest = register(source, source, controls=controls, attachment=attachment)
    assert (rest.points - controls).norm(dim=1).max() < 1e-6
    drift = (result.points - controls - shift).mean(0).norm()
    # the translation itself: chamfer's nearest neighbours let the points slide along the
    # sphere (measured 0.85 mm off), pointcloud's and varifold's kernels do not
    if attachment != "chamfer":
        assert drift < 0.5


def test_the_chamfer_attachment_equals_a_kd_tree_reference():
    from bladder4d.tracking.attachments import chamfer

    (source, target), _ = _targets((1.0, 0.0, 0.0))
    ours = float(chamfer(source.cell_centres, source.cell_tensors, target, 1.0))
    a, b = source.cell_centres.numpy(), target.cell_centres.numpy()
    reference = 0.5 * ((cKDTree(b).query(a)[0] ** 2).mean() + (cKDTree(a).query(b)[0] ** 2).mean())
    assert ours == pytest.approx(reference, rel=1e-10)


def test_adam_minimises_like_lbfgs():
    from bladder4d.tracking.register import minimise

    centre = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)

    def bowl(x):
        return ((x - centre) ** 2 * torch.tensor([1.0, 4.0, 9.0], dtype=torch.float64)).sum()

    # L-BFGS converges; Adam with a fixed learning rate reaches a neighbourhood of about
    # its step and stops when the loss no longer falls
    for optimizer, step, within in (("adam", 0.05, 0.05), ("lbfgs", 1.0, 1e-6)):
        x, iterations = minimise(bowl, torch.zeros(3, dtype=torch.float64), max_iterations=2000,
                                 tolerance=1e-12, optimizer=optimizer, step=step)
        assert (x - centre).abs().max() < within and iterations > 0, optimizer


@pytest.mark.parametrize("options", [{"controls": "grid", "control_spacing_mm": 6.0},
                                     {"mode": "sequential"}])
def test_grid_controls_and_sequential_mode_follow_a_known_motion(options):
    shifts = np.array([[0.0, 0.0, 0.0], [1.5, -1.0, 0.5], [3.0, -2.0, 1.0]])
    masks, affine = moving_ellipsoid(shifts)
    mesh, _ = bladder4d.mesh_mask(masks[..., 0], affine, vertices=200)
    tracked = bladder4d.track(masks, affine, mesh, **options)
    error = np.linalg.norm(tracked.positions - mesh.vertices - shifts[:, None], axis=-1)
    # within the tool's per-frame tolerance, half a voxel (sequential drifts: 0.55 mm at
    # frame 2 against 0.34 anchored)
    assert error.mean(1).max() < contour_tolerance(np.array([1.0, 1.0, 1.5]))
