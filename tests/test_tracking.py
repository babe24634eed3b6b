import html
import re

import numpy as np
import pytest
import torch

from bladder4d import pipeline
from bladder4d.errors import BadInput
from bladder4d.io import read_stage
from bladder4d.tracking import hamiltonian, hamiltonian_rhs, shoot
from tests.conftest import (
    frog_known_motion,
    frog_organ,
    known_motion_files,
    worst_frame_errors,
)


def test_gaussian_kernel_equals_the_direct_exponential():
    """The base-2 matmul form of the kernel against exp(-|x - y|^2 / sigma^2) from direct
    differences, in float64 and float32 (organ-sized coordinates), the far pairs at 1e-13."""
    from bladder4d.tracking.kernels import gaussian

    gen = torch.Generator().manual_seed(1)
    x, y = (40 * torch.randn(n, 3, dtype=torch.float64, generator=gen) for n in (300, 250))
    direct = torch.exp(-((x[:, None] - y[None]) ** 2).sum(-1) / 6.0**2).clamp_min(
        float(np.exp(-30.0)))
    assert torch.allclose(gaussian(x, y, 6.0), direct, rtol=1e-10, atol=0)
    single = gaussian(x.float(), y.float(), 6.0).double()
    assert torch.allclose(single, direct, rtol=1e-4, atol=1e-6)


def test_closed_form_hamiltonian_gradient_equals_autograd():
    gen = torch.Generator().manual_seed(0)
    q = (torch.randn(40, 3, generator=gen, dtype=torch.float64) * 10).requires_grad_()
    mu = torch.randn(40, 3, generator=gen, dtype=torch.float64).requires_grad_()
    dq_auto, dmu_auto = torch.autograd.grad(hamiltonian(q, mu, 8.0), (mu, q))
    dq, dmu = hamiltonian_rhs(q, mu, 8.0)
    assert torch.allclose(dq, dq_auto, atol=1e-8)
    assert torch.allclose(dmu, -dmu_auto, atol=1e-8)


def test_closed_form_backward_of_the_geodesic_equals_autograd():
    from bladder4d.tracking.kernels import gaussian
    from bladder4d.tracking.shooting import ShootingRHS

    gen = torch.Generator().manual_seed(2)
    q = (torch.randn(30, 3, generator=gen, dtype=torch.float64) * 5).requires_grad_()
    mu = torch.randn(30, 3, generator=gen, dtype=torch.float64).requires_grad_()
    x = (torch.randn(20, 3, generator=gen, dtype=torch.float64) * 5).requires_grad_()
    ours = ShootingRHS.apply(q, mu, x, 6.0)
    plain = (*hamiltonian_rhs(q, mu, 6.0), gaussian(x, q, 6.0) @ mu)
    _assert_same_values_and_gradients(ours, plain, (q, mu, x), gen)


def _assert_same_values_and_gradients(ours, plain, inputs, gen) -> None:
    """Outputs equal to 1e-12 and their vector-Jacobian products for one random cotangent per
    output equal to 1e-8 (float64): a closed-form backward against autograd."""
    cotangents = [torch.randn(o.shape, generator=gen, dtype=torch.float64) for o in ours]
    grads = [torch.autograd.grad(sum((o * c).sum() for o, c in zip(outs, cotangents,
                                                                    strict=True)), inputs)
             for outs in (ours, plain)]
    for mine, reference in zip(*grads, strict=True):
        assert torch.allclose(mine, reference, atol=1e-8)
    for mine, reference in zip(ours, plain, strict=True):
        assert torch.allclose(mine, reference, atol=1e-12)


def test_shooting_conserves_the_hamiltonian():
    gen = torch.Generator().manual_seed(1)
    q = torch.randn(30, 3, generator=gen, dtype=torch.float64) * 6
    mu = torch.randn(30, 3, generator=gen, dtype=torch.float64) * 0.3
    q1, mu1, _ = shoot(q, mu, 8.0, 30, "rk4")
    assert float(hamiltonian(q1, mu1, 8.0)) == pytest.approx(float(hamiltonian(q, mu, 8.0)),
                                                             rel=1e-6)


def assert_tracking_goals(track_path, truth) -> None:
    """The tracking goals on the quick phantom (12 frames, two cycles of 6): every frame within
    0.5 mm of the truth on average."""
    tr = read_stage(track_path, "track")
    score = pipeline.score_stage(track_path, truth, None)
    per_frame = np.array(score["per_frame_mean_mm"])
    assert per_frame.max() <= 0.5
    assert score["vertex_error_max_mm"] <= 1.5
    assert tr["error"][-1] <= 0.4
    # no drift: the error back at rest (frame 6, end of cycle 1; frame 11 near rest)
    # is no larger than at the cycle's peak (frame 3, 9)
    assert per_frame[6] <= per_frame[3] and per_frame[11] <= per_frame[9]
    assert tr["diagnostics/inverted_quads"].sum() == 0
    assert tr["trajectories"].shape == (12, len(tr["trajectories"][0]), 3)
    assert np.isfinite(tr["trajectories"]).all()


def test_tracking_the_phantom_against_ground_truth(tracked):
    # the packaged defaults: measured worst-frame mean 0.36 mm, max 1.25 mm, last contour
    # error 0.19 mm
    out, _, _, truth, _ = tracked
    assert_tracking_goals(out / "track.h5", truth)


def test_the_fast_preset_meets_the_same_goals(phantom_files, tmp_path):
    # configs/fast.toml (3 time points): measured 0.36 mm, 1.24 mm, 0.19 mm
    from pathlib import Path

    from bladder4d.config import tomllib

    seq, truth, cfg = phantom_files
    fast = tomllib.loads((Path(__file__).parents[1] / "configs" / "fast.toml").read_text())
    cfg = {section: dict(values) for section, values in cfg.items()}
    cfg["track"].update(fast["track"])
    assert cfg["track"]["time_points"] < 15  # really the faster integration
    pipeline.track_stage(seq, tmp_path / "track.h5", cfg, None, None, None, False, False)
    assert_tracking_goals(tmp_path / "track.h5", truth)


def test_resume_gives_the_same_result_as_an_uninterrupted_run(phantom_files, tmp_path):
    seq, _, cfg = phantom_files
    cfg = {k: dict(v) for k, v in cfg.items()}
    cfg["track"]["checkpoint_every"] = 2
    mesh_h5 = tmp_path / "mesh.h5"
    pipeline.mesh_stage(seq, mesh_h5, cfg, 0, None, None)
    full = tmp_path / "full.h5"
    pipeline.track_stage(seq, full, cfg, mesh_h5, "0:4", None, False, False)
    part = tmp_path / "part.h5"
    pipeline.track_stage(seq, part, cfg, mesh_h5, "0:2", None, False, False)
    # a run killed after frame 1 leaves its checkpoint; fake that with the 2-frame result
    part.rename(tmp_path / "resumed.h5.partial")
    pipeline.track_stage(seq, tmp_path / "resumed.h5", cfg, mesh_h5, "0:4", None, True, False)
    a = read_stage(full, "track")["trajectories"]
    b = read_stage(tmp_path / "resumed.h5", "track")["trajectories"]
    assert np.allclose(a, b, atol=1e-9)
    assert not (tmp_path / "resumed.h5.partial").exists()


def test_bad_track_inputs(phantom_files, tmp_path):
    seq, truth, cfg = phantom_files
    with pytest.raises(BadInput, match="expected a 'mesh' or 'track' file"):
        pipeline.track_stage(seq, tmp_path / "t.h5", cfg, truth, None, None, False, False)
    with pytest.raises(BadInput, match="at least 2"):
        pipeline.track_stage(seq, tmp_path / "t.h5", cfg, None, "0:1", None, False, False)
    assert not (tmp_path / "t.h5").exists()


def test_varifold_tensor_form_and_cell_summary_against_a_direct_sum():
    from bladder4d.mesh import mask_surface
    from bladder4d.tracking.attachments import Target, varifold
    from tests.conftest import ball

    verts, tris = mask_surface(ball(28, 8.0), np.eye(4), 0.5)
    exact = Target.from_surface(verts, tris, torch.float64)
    summed = Target.from_surface(verts, tris, torch.float64, cell=2.0)
    assert len(summed.cell_centres) < len(exact.cell_centres) / 3
    # the unoriented varifold self-product by its definition, in numpy
    c, n = exact.cell_centres.numpy(), exact.cell_normals.numpy()
    k = np.exp(-((c[:, None] - c[None]) ** 2).sum(-1) / 4.0**2)
    norms = np.linalg.norm(n, axis=1)
    direct = (k * (n @ n.T) ** 2 / np.outer(norms, norms)).sum()
    assert exact.self_product("varifold", 4.0) == pytest.approx(direct, rel=1e-10)
    assert summed.self_product("varifold", 4.0) == pytest.approx(direct, rel=0.01)
    # a moved source: the summary changes the distance by little
    moved = Target.from_surface(verts * 1.05 + 0.3, tris, torch.float64)
    d_exact = float(varifold(moved.cell_centres, moved.cell_tensors, exact, 4.0))
    d_summed = float(varifold(moved.cell_centres, moved.cell_tensors, summed, 4.0))
    assert d_summed == pytest.approx(d_exact, rel=0.03)
    # equal surfaces on the same absolute cells: exactly zero
    assert float(varifold(summed.cell_centres, summed.cell_tensors, summed, 4.0)) == \
        pytest.approx(0.0, abs=1e-9)


def test_grid_weights_count_each_element_by_how_precisely_the_grid_places_it():
    from bladder4d.geometry import rotation
    from bladder4d.mesh import mask_surface
    from bladder4d.tracking.attachments import Target, grid_weights
    from tests.conftest import ball

    slices = np.diag([1.0, 1.0, 3.0])  # 3 mm slices of 1 mm pixels
    normals = torch.tensor([[2.0, 0, 0], [0, 0, 0.5], [1.0, 0, 1.0]], dtype=torch.float64)
    # across the slices: a pixel (1); along them: a slice (1/3); at 45 degrees sqrt(1/5)
    assert np.allclose(grid_weights(normals, slices).numpy(), [1, 1 / 3, 1 / np.sqrt(5)])
    # the slices counted as at most twice the pixels
    assert np.allclose(grid_weights(normals, slices, max_ratio=2.0).numpy(),
                       [1, 1 / 2, 1 / np.sqrt(2.5)])
    turn = rotation([0.3, -1.0, 0.5], 35)  # an oblique grid and the normals turned with it
    assert np.allclose(grid_weights(normals @ torch.as_tensor(turn).T, turn @ slices),
                       grid_weights(normals, slices))
    assert np.allclose(grid_weights(normals, 0.8 * turn).numpy(), 1)  # isotropic: all alike
    # the weighted varifold by its definition: the elements' weights multiply
    verts, tris = mask_surface(ball(28, 8.0), np.eye(4), 0.5)
    weighted = Target.levels_from_surface(verts, tris, torch.float64,
                                          voxel_axes_mm=slices)[0]
    c, n = weighted.cell_centres.numpy(), weighted.cell_normals.numpy()
    w = grid_weights(torch.as_tensor(n), slices).numpy()
    k = np.exp(-((c[:, None] - c[None]) ** 2).sum(-1) / 4.0**2)
    norms = np.linalg.norm(n, axis=1)
    direct = (k * np.outer(w, w) * (n @ n.T) ** 2 / np.outer(norms, norms)).sum()
    assert weighted.self_product("varifold", 4.0) == pytest.approx(direct, rel=1e-10)


def test_contours_weighted_by_how_the_slices_place_them_track_better(tmp_path):
    """The frog kidney as a mask of oblique 0.8 x 0.8 x 5 mm slices, moved by breathing-like
    motion on them (as `phantom --from` moves a user's mask): with each contour element
    counted by how precisely the slices place it (``track.grid_weighting``), the worst-frame
    mean vertex error is lower than with every element alike (0.58 against 0.67 mm when
    measured; docs/choices.md)."""
    from bladder4d import config, phantom
    from scripts.bench_track_real import lattice

    cfg = config.load()
    mask, mask_affine = frog_organ(8, cfg)
    mask, mask_affine = phantom.rasterised(mask, mask_affine, lattice("oblique 0.8x0.8x5"))
    known = phantom.organ_motion(mask, mask_affine, "breathing", 5, 8)
    frames, out_affine = phantom.moving_frames(mask, mask_affine, known)
    seq, truth = known_motion_files(tmp_path, frames, out_affine, known)
    default = cfg["track"]["grid_weighting"]
    assert default > 1  # the default weighs them
    worst = worst_frame_errors(seq, truth, cfg, "grid_weighting", (default, 0.0), tmp_path)
    assert worst[default] < worst[0.0]


def test_a_small_organ_on_thick_slices_is_tracked_better_by_a_kernel_of_four_slices(tmp_path):
    """The frog spleen (6 mL) drifting 7 mm across oblique 1.2 x 1.2 x 3 mm slices: with the
    automatic kernel (raised from 3.5 mesh edges, 8 mm, to four slices, 12 mm) the worst-frame
    mean vertex error is lower than with three slices (9 mm), whose flow follows the
    staircase that each frame's slices cut from the organ (0.57 against 0.67 mm when
    measured; docs/choices.md)."""
    from bladder4d import config

    cfg = config.load()
    seq, truth, _ = frog_known_motion(tmp_path, 14, "drift", "oblique 1.2x1.2x3", cfg)
    assert cfg["track"]["kernel_width"] == 0  # automatic
    worst = worst_frame_errors(seq, truth, cfg, "kernel_width", (0.0, 9.0), tmp_path)
    assert worst[0.0] < worst[9.0] - 0.05


def test_a_real_organ_on_isotropic_1mm_voxels_is_tracked_within_the_breathing_goal(tmp_path):
    """The frog spleen breathing (+-10 % along its axes and a 5 mm push) on 1 mm voxels turned
    by 30 degrees, the grid of a 3D dynamic sequence: the worst-frame mean vertex error is
    within the 0.5 mm goal for small breathing motion and under a third of the error of
    leaving the vertices at rest (0.21 mm of 1.13 when measured; *Isotropic 1 mm voxels* in
    docs/accuracy.md)."""
    from bladder4d import config

    cfg = config.load()
    seq, _, known = frog_known_motion(tmp_path, 14, "breathing", "oblique 1x1x1", cfg)
    pipeline.track_stage(seq, tmp_path / "track.h5", cfg, None, None, None, False, False)
    tracked = read_stage(tmp_path / "track.h5", "track")["trajectories"]
    true = known.trajectories(tracked[0])
    worst = np.linalg.norm(tracked - true, axis=-1).mean(1).max()
    at_rest = np.linalg.norm(true - tracked[0], axis=-1).mean(1).max()
    assert worst <= 0.5 and worst < at_rest / 3


def test_the_bench_tracks_from_the_truths_affine_part_in_world_millimetres(tmp_path):
    """`bench_track_real.py --true-affine`: with the truth's affine part in place of the
    affine start, a 2 mL ellipsoid that is only stretched and shifted (no push: the affine
    part is the whole motion) about a point 10 mm from its own centre is tracked to the
    voxel scale of its contours (0.26 mm when measured, the fitted affine start 0.27); the
    same affine taken about a point 10 mm further off leaves it farther (0.57)."""
    import dataclasses

    from bladder4d import config, phantom
    from bladder4d.pipeline.mesh import mesh_from
    from scripts.bench_track_real import true_affine_error

    g = np.indices((40, 40, 40)).astype(float)
    mask = (((g - np.array([24.0, 20, 20]).reshape(3, 1, 1, 1))
             / np.array([9.0, 7, 6]).reshape(3, 1, 1, 1)) ** 2).sum(0) <= 1
    n = 3
    s = np.sin(np.pi * np.arange(n) / (2 * (n - 1))) ** 2
    known = phantom.Motion(
        centre=np.array([14.0, 20.0, 20.0]),  # 10 mm from the organ's own centre
        linear=np.stack([np.diag([1 + 0.12 * v, 1 - 0.06 * v, 1.0]) for v in s]),
        amplitude=np.zeros(n), push_centre=np.zeros(3), push_direction=np.array([1.0, 0, 0]),
        push_width=8.0, drift=s[:, None] * np.array([0.0, 2.5, -1.5]))
    frames, affine = phantom.moving_frames(mask, np.eye(4), known)
    seq, _ = known_motion_files(tmp_path, frames, affine, known)
    cfg = config.load()
    mesh, _, _ = mesh_from(seq, cfg, 0, None)
    given = true_affine_error(cfg, seq, mesh, known, n)
    assert given < 0.35
    off = dataclasses.replace(known, centre=known.centre + np.array([10.0, 0.0, 0.0]))
    assert true_affine_error(cfg, seq, mesh, off, n) > given + 0.2


def test_transported_elements_equal_the_elements_of_the_mapped_surface():
    # each triangle its own (flat) element: the Jacobian transport is exact for an affine map
    from bladder4d.mesh import mask_surface
    from bladder4d.tracking.attachments import Target, transported
    from tests.conftest import ball

    verts, tris = mask_surface(ball(20, 6.0), np.eye(4), 0.5)
    a = np.array([[1.2, 0.1, 0.0], [-0.2, 0.9, 0.3], [0.05, 0.0, 0.7]])
    source = Target.from_surface(verts, tris, torch.float64)
    mapped = Target.from_surface(verts @ a.T, tris, torch.float64)
    jac = torch.as_tensor(a).expand(len(tris), 3, 3)
    tensors, normals = transported(source.cell_tensors, source.cell_normals, jac)
    assert torch.allclose(tensors, mapped.cell_tensors, atol=1e-12)
    assert torch.allclose(normals, mapped.cell_normals, atol=1e-12)


def test_flow_jacobians_equal_autograd_of_the_flow():
    from bladder4d.tracking.shooting import shoot_jacobians

    gen = torch.Generator().manual_seed(4)
    q = torch.randn(15, 3, generator=gen, dtype=torch.float64) * 5
    mu = torch.randn(15, 3, generator=gen, dtype=torch.float64) * 2
    x = torch.randn(4, 3, generator=gen, dtype=torch.float64) * 5
    _, jac = shoot_jacobians(q, mu, 6.0, x, 5, "rk4")
    for i in range(len(x)):
        flow = lambda p: shoot(q, mu, 6.0, 5, "rk4", points=p[None])[2][0]  # noqa: E731
        reference = torch.autograd.functional.jacobian(flow, x[i])
        assert torch.allclose(jac[i], reference, atol=1e-10)
    assert (jac - torch.eye(3, dtype=torch.float64)).abs().max() > 0.05  # really deformed


def _sphere_targets(shift=(0.0, 0.0, 0.0), scale=1.0):
    from bladder4d.mesh import mask_surface
    from bladder4d.tracking.attachments import Target
    from tests.conftest import ball

    source = mask_surface(ball(40, 10.0), np.eye(4), 0.5)
    moved = mask_surface(ball(40, 10.0 * scale, centre=19.5 + np.array(shift)), np.eye(4), 0.5)
    centre = source[0].mean(0)
    return [Target.from_surface(v - centre, f, torch.float64, cell=3.0) for v, f in
            (source, moved)], torch.as_tensor(source[0][::40] - centre)


def test_a_frame_equal_to_the_reference_is_registered_to_the_identity():
    from bladder4d.tracking.register import register

    (source, _), controls = _sphere_targets()
    # a warm start far from rest (as after a frame of large motion) must not stick
    warm = torch.full_like(controls, 0.3)
    shifted = torch.eye(4, dtype=torch.float64)
    shifted[:3, 3] = torch.tensor([2.0, -1.0, 0.5])
    result = register(source, source, controls=controls, momenta=warm, affine=shifted)
    assert (result.points - controls).norm(dim=1).max() < 1e-6


def test_a_warm_start_that_fits_the_finest_level_is_refined_there_alone():
    """Warm-started from its own converged result, a registration of the same pair skips
    the coarse level: fewer iterations than from rest or through the coarse level again,
    and a loss no higher than the first's."""
    from bladder4d.tracking.register import register

    (source, target), controls = _sphere_targets(shift=(1.0, -0.5, 0.5), scale=1.1)
    first = register(source, target, controls=controls)
    warm = {"momenta": first.momenta, "affine": first.affine}
    again = register(source, target, controls=controls, **warm)
    coarse = register(source, target, controls=controls, refine_warm_start=False, **warm)
    assert again.loss <= first.loss
    assert again.iterations < min(first.iterations, coarse.iterations)


def test_an_affine_motion_is_found_by_the_affine_start():
    from bladder4d.tracking.register import register

    (source, target), controls = _sphere_targets(shift=(3.0, -2.0, 1.0), scale=1.15)
    result = register(source, target, controls=controls, regularity=1e3)  # no LDDMM to speak of
    truth = controls * 1.15 + torch.tensor([3.0, -2.0, 1.0], dtype=torch.float64)
    assert (result.points - truth).norm(dim=1).mean() < 0.5


def test_the_robust_affine_is_not_bent_by_a_local_change_of_shape():
    """A ball scaled anisotropically and shifted, its top flattened by 5 mm (a local change):
    the least-squares affine trades the flat top against a shorter, lower ball; the robust
    refit finds the affine of the rest (measured: 0.13 against 0.69 mm on the surface)."""
    from bladder4d.mesh import mask_surface
    from bladder4d.tracking.attachments import Target
    from bladder4d.tracking.register import register

    n, a = 72, 20.0
    c0 = np.full(3, (n - 1) / 2)
    scale, shift = np.diag([1.08, 1.0, 0.92]), np.array([1.5, -1.0, 2.0])
    g = np.indices((n, n, n)).reshape(3, -1).T.astype(float)
    u = (g - c0 - shift) @ np.linalg.inv(scale).T + c0  # in the reference ball's frame
    moved = (np.linalg.norm(u - c0, axis=1) <= a) & (u[:, 2] - c0[2] < a - 5.0)
    ball = np.linalg.norm(g - c0, axis=1) <= a
    source, target = [Target.from_surface(v - c0, f, torch.float64, cell=3.0) for v, f in
                      (mask_surface(m.reshape(n, n, n), np.eye(4), 0.5) for m in (ball, moved))]
    x = source.cell_centres
    truth = x @ torch.as_tensor(scale).T + torch.as_tensor(shift)
    errors = []
    for robust in (False, True):
        matrix = register(source, target, controls=x, regularity=1e3,
                          affine_robust=robust).affine
        errors.append(float((x @ matrix[:3, :3].T + matrix[:3, 3] - truth).norm(dim=1).mean()))
    assert errors[1] < 0.25 and errors[1] < 0.3 * errors[0]


def test_the_rotations_a_contour_cannot_show_are_a_round_organs_own_axes():
    """A ball shows no rotation, a spheroid none about its own axis, a flattened ellipsoid
    (18 x 12 x 7) every one."""
    from bladder4d.mesh import mask_surface
    from bladder4d.tracking.attachments import Target
    from bladder4d.tracking.register import unseen_rotations

    n = 44
    grid = np.indices((n, n, n)).reshape(3, -1).T - (n - 1) / 2
    axes = {}
    for semi_axes in ((12, 12, 12), (14, 9, 9), (18, 12, 7)):
        inside = ((grid / np.array(semi_axes)) ** 2).sum(1) <= 1
        verts, tris = mask_surface(inside.reshape(n, n, n), np.eye(4), 0.5)
        source = Target.from_surface(verts - verts.mean(0), tris, torch.float64, cell=3.0)
        radius = float(source.cell_centres.norm(dim=1).pow(2).mean().sqrt())
        axes[semi_axes] = unseen_rotations(source, radius=radius, threshold=0.075)
    assert len(axes[12, 12, 12]) == 3
    assert len(axes[14, 9, 9]) == 1 and abs(float(axes[14, 9, 9][0, 0])) > 0.99
    assert len(axes[18, 12, 7]) == 0


def test_the_turn_held_at_none_is_the_bulk_s_not_a_part_s():
    """The turn undone about an unseen axis is that of the bulk of the points: a global 3
    degree turn (with a shift) is found, a cap turned 15 degrees on its own is not taken
    for a turn of the whole (plain least squares: 3.1 degrees)."""
    from bladder4d.tracking.register import _rotation, _turn

    gen = torch.Generator().manual_seed(0)
    x = torch.randn(2000, 3, dtype=torch.float64, generator=gen)
    x = x / x.norm(dim=1, keepdim=True) * torch.tensor([14.0, 9.0, 9.0], dtype=torch.float64)
    axis = torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64)

    def turned(degrees, points):
        w = torch.tensor([np.radians(degrees), 0.0, 0.0], dtype=torch.float64)
        return points @ _rotation(w).T - points

    whole = turned(3.0, x) + torch.tensor([0.5, -0.2, 0.1], dtype=torch.float64)
    cap = torch.zeros_like(x)
    cap[x[:, 1] > 6] = turned(15.0, x[x[:, 1] > 6])
    assert np.degrees(float(_turn(x, whole, axis)[0])) == pytest.approx(3.0, abs=0.01)
    assert abs(np.degrees(float(_turn(x, cap, axis)[0]))) < 0.01
    assert np.degrees(float(_turn(x, whole + cap, axis)[0])) == pytest.approx(3.0, abs=0.01)


def test_the_turn_undone_is_folded_into_the_stored_affine_and_momenta(monkeypatch):
    """A spheroid (one unseen axis) registered onto a ridged copy of itself: the result has
    no net turn about its axis (under 0.05 degrees), and the stored affine and momenta, shot
    again, give the returned points, also when the turn undone is large (5 degrees, forced)."""
    import importlib

    from bladder4d.mesh import mask_surface
    from bladder4d.tracking.attachments import Target
    from bladder4d.tracking.shooting import shoot

    register_module = importlib.import_module("bladder4d.tracking.register")
    n = 48
    grid = np.indices((n, n, n)).reshape(3, -1).T - (n - 1) / 2
    rho = np.sqrt(((grid / np.array([15.0, 10.0, 10.0])) ** 2).sum(1))
    phi = np.arctan2(grid[:, 2], grid[:, 1])
    ridged = rho * (1 - 0.06 * np.sin(3 * phi + grid[:, 0] / 3.0))
    surfaces = [mask_surface((r <= 1).reshape(n, n, n), np.eye(4), 0.5) for r in (rho, ridged)]
    centre = surfaces[0][0].mean(0)
    source, target = [Target.from_surface(v - centre, f, torch.float64, cell=3.0)
                      for v, f in surfaces]
    controls = torch.as_tensor(surfaces[0][0][::25] - centre)
    axis = torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64)

    def refolded(result):
        moved = controls @ result.affine[:3, :3].T + result.affine[:3, 3]
        return shoot(moved, result.momenta, 6.0, 2, "midpoint")[0]

    result = register_module.register(source, target, controls=controls, kernel_width_mm=6.0)
    turn = register_module._turn(controls - controls.mean(0), result.points - controls, axis)
    assert abs(float(turn[0])) < np.radians(0.05)
    assert (refolded(result) - result.points).norm(dim=1).max() < 1e-9

    forced = torch.tensor([np.radians(5.0), 0.0, 0.0], dtype=torch.float64)
    monkeypatch.setattr(register_module, "_turn", lambda x, d, axes: forced)
    turned = register_module.register(source, target, controls=controls, kernel_width_mm=6.0)
    assert (turned.points - result.points).norm(dim=1).mean() > 0.5
    assert (refolded(turned) - turned.points).norm(dim=1).max() < 1e-9


def test_a_round_organ_drifting_across_thick_slices_is_not_turned(tmp_path):
    """The frog's eye (one unseen axis) drifting 7 mm across oblique 1.2 x 1.2 x 3 mm
    slices: the contours' voxel-scale differences turn it about its own axis unless that
    turn is held at none (worst-frame mean vertex error measured 0.75 against 1.22 mm)."""
    from bladder4d import config
    from scripts.bench_track_real import GRIDS, ORGANS

    cfg = config.load()
    seq, truth, _ = frog_known_motion(tmp_path, ORGANS["eye"], "drift", GRIDS["eye"], cfg)
    worst = worst_frame_errors(seq, truth, cfg, "unseen_rotation", (0.075, 0.0), tmp_path)
    assert worst[0.075] <= 0.85
    assert worst[0.075] < 0.8 * worst[0.0]


def test_a_diverging_optimiser_is_retried_with_another_step(monkeypatch):
    import importlib

    register_module = importlib.import_module("bladder4d.tracking.register")
    register = register_module.register

    (source, target), controls = _sphere_targets(shift=(2.0, 0.0, 0.0))
    seen = []
    real = register_module.minimise

    def first_diverges(objective, start, *, optimizer, step, **kw):
        seen.append((optimizer, step))
        if len(seen) == 1:
            raise FloatingPointError
        return real(objective, start, optimizer=optimizer, step=step, **kw)

    monkeypatch.setattr(register_module, "minimise", first_diverges)
    result = register(source, target, controls=controls, attachment_widths_mm=(4.0,))
    assert result.retries == 1
    assert seen[0] != seen[1]  # the retry changed the step
    assert torch.isfinite(result.points).all()


def test_the_optimiser_evaluates_no_point_twice():
    """L-BFGS takes up each step at the point its last line search accepted, and the
    convergence check reads it too: those are served from the evaluations already made, so
    that no point is evaluated twice, and the minimum of Rosenbrock's function is reached."""
    import importlib

    minimise = importlib.import_module("bladder4d.tracking.register").minimise
    points = []

    def rosenbrock(x):
        points.append(x.detach().clone())
        return (1 - x[0]) ** 2 + 100 * (x[1] - x[0] ** 2) ** 2

    x, iterations = minimise(rosenbrock, torch.tensor([-1.2, 1.0], dtype=torch.float64),
                             max_iterations=60, tolerance=1e-12)
    assert torch.allclose(x, torch.ones(2, dtype=torch.float64), atol=1e-4)
    assert iterations > 5  # several steps, each taken up where the last one stopped
    distinct = {tuple(p.tolist()) for p in points}
    assert len(distinct) == len(points)


def test_varifold_product_gradient_equals_autograd():
    from bladder4d.tracking.attachments import VarifoldProduct
    from bladder4d.tracking.kernels import gaussian

    gen = torch.Generator().manual_seed(3)
    args = [(torch.randn(n, d, dtype=torch.float64, generator=gen) * s).requires_grad_(True)
            for n, d, s in ((40, 3, 5.0), (40, 6, 1.0), (55, 3, 5.0), (55, 6, 1.0))]
    double = torch.tensor([1.0, 1.0, 1.0, 2.0, 2.0, 2.0], dtype=torch.float64)

    def plain(c1, t1, c2, t2):
        return (gaussian(c1, c2, 4.0) * ((t1 * double) @ t2.T)).sum()

    ours = torch.autograd.grad(VarifoldProduct.apply(*args, 4.0), args)
    reference = torch.autograd.grad(plain(*args), args)
    with torch.no_grad():
        assert float(VarifoldProduct.apply(*args, 4.0)) == pytest.approx(float(plain(*args)),
                                                                          rel=1e-12)
    for a, b in zip(ours, reference, strict=True):
        assert torch.allclose(a, b, rtol=0, atol=1e-10 * float(b.abs().max()))
    # a fixed target: the one-sided forward, which takes the gradient's products with K
    fixed = [a.detach() for a in args[2:]]
    ours = torch.autograd.grad(VarifoldProduct.apply(*args[:2], *fixed, 4.0), args[:2])
    reference = torch.autograd.grad(plain(*args[:2], *fixed), args[:2])
    for a, b in zip(ours, reference, strict=True):
        assert torch.allclose(a, b, rtol=0, atol=1e-10 * float(b.abs().max()))
    # the self term (one tensor on both sides) sums both sides' gradients
    c, t = args[0], args[1]
    ours = torch.autograd.grad(VarifoldProduct.apply(c, t, c, t, 4.0), (c, t))
    reference = torch.autograd.grad(plain(c, t, c, t), (c, t))
    for a, b in zip(ours, reference, strict=True):
        assert torch.allclose(a, b, rtol=0, atol=1e-10 * float(b.abs().max()))


def test_the_kernel_product_by_blocks_of_rows_equals_the_whole_matrix_s():
    """K(x, y) @ v made a block of rows at a time (large organs' contours) against the product
    of the whole kernel matrix, in float64 and float32, with a last block shorter than the
    rest; and the one-sided varifold product (its forward takes that path) against the plain
    expression, value and gradient, at that size."""
    from bladder4d.tracking.attachments import VarifoldProduct
    from bladder4d.tracking.kernels import BLOCK_ENTRIES, BLOCKED_FROM, gaussian, gaussian_product

    gen = torch.Generator().manual_seed(4)
    n, m = 1503, BLOCKED_FROM // 1400  # blocks of 175 rows, the last one of 103
    assert n * m >= BLOCKED_FROM and n % (BLOCK_ENTRIES // m) != 0
    x, y = (30 * torch.randn(k, 3, dtype=torch.float64, generator=gen) for k in (n, m))
    values = torch.randn(m, 24, dtype=torch.float64, generator=gen)
    whole = gaussian(x, y, 7.0) @ values
    assert torch.allclose(gaussian_product(x, y, values, 7.0), whole, rtol=0,
                          atol=1e-12 * float(whole.abs().max()))
    single = gaussian_product(x.float(), y.float(), values.float(), 7.0).double()
    assert torch.allclose(single, whole, rtol=0, atol=1e-5 * float(whole.abs().max()))

    c1 = x.clone().requires_grad_(True)
    t1 = torch.randn(n, 6, dtype=torch.float64, generator=gen).requires_grad_(True)
    t2 = torch.randn(m, 6, dtype=torch.float64, generator=gen)
    double = torch.tensor([1.0, 1.0, 1.0, 2.0, 2.0, 2.0], dtype=torch.float64)
    ours = VarifoldProduct.apply(c1, t1, y, t2, 7.0)
    plain = (gaussian(c1, y, 7.0) * ((t1 * double) @ t2.T)).sum()
    assert float(ours.detach()) == pytest.approx(float(plain.detach()), rel=1e-12)
    for a, b in zip(torch.autograd.grad(ours, (c1, t1)), torch.autograd.grad(plain, (c1, t1)),
                    strict=True):
        assert torch.allclose(a, b, rtol=0, atol=1e-10 * float(b.abs().max()))


def test_a_sequence_that_comes_back_to_rest_returns_the_vertices(tmp_path):
    """Frames equal to frame 0 (a still sequence, and the end of a cycle) give zero motion,
    whatever the warm start of the frames before."""

    from bladder4d import phantom
    from tests.conftest import ball, quick_config

    organ = ball(36, 11.0) | ball(36, 7.0, centre=(17.5, 17.5, 26.0))  # a domed ball
    affine = np.diag([1.0, -1.0, 1.5, 1.0])
    motion = phantom.organ_motion(organ, affine, "breathing", 5, 4)
    frames, out_affine = phantom.moving_frames(organ, affine, motion)
    assert (frames[..., 4] == frames[..., 0]).all()  # the cycle is back at rest
    known_motion_files(tmp_path, frames, out_affine, motion)
    cfg = quick_config()
    pipeline.track_stage(tmp_path / "seq.nii.gz", tmp_path / "t.h5", cfg, None, None, None,
                         False, False)
    traj = read_stage(tmp_path / "t.h5", "track")["trajectories"]
    rest = np.linalg.norm(traj[4] - traj[0], axis=1)
    assert rest.mean() <= 0.05
    score = pipeline.score_stage(tmp_path / "t.h5", tmp_path / "truth.h5", None)
    assert max(score["per_frame_mean_mm"]) <= 0.5  # the goal for small breathing motion
    moved = np.linalg.norm(traj[2] - traj[0], axis=1).mean()
    assert moved > 1.0  # it did move in between


def test_smoothing_over_time_lowers_the_error_of_jittered_frames_and_keeps_rest(tmp_path):
    """Each frame's own segmentation noise is smoothed away along time (the strength chosen
    by cross-validation), and frames equal to frame 0 stay exactly at rest."""
    from bladder4d import phantom
    from tests.conftest import ball, quick_config

    organ = ball(36, 11.0) | ball(36, 7.0, centre=(17.5, 17.5, 26.0))  # a domed ball
    affine = np.diag([1.0, -1.0, 1.5, 1.0])
    motion = phantom.organ_motion(organ, affine, "breathing", 21, 20)
    frames, out_affine = phantom.moving_frames(organ, affine, motion, jitter_mm=0.3)
    seq, truth = known_motion_files(tmp_path, frames, out_affine, motion)
    worst = worst_frame_errors(seq, truth, quick_config(), "temporal_smoothing",
                               ("off", "auto"), tmp_path)
    assert worst["auto"] < 0.85 * worst["off"]  # measured 0.918 against 1.250 mm
    stored = read_stage(tmp_path / "temporal_smoothing_auto.h5", "track")
    assert stored.attrs["temporal_strength"] > 0
    shift = np.linalg.norm(stored["trajectories"] - stored["trajectories_registered"], axis=-1)
    np.testing.assert_allclose(stored["diagnostics/temporal_shift"], shift.mean(1), atol=1e-9)
    assert shift[0].max() == 0.0 and shift[1:].mean() > 0.05
    assert "trajectories_registered" not in read_stage(
        tmp_path / "temporal_smoothing_off.h5", "track").data
    # the registrations are those of the track left unsmoothed: score gives their error
    score = pipeline.score_stage(tmp_path / "temporal_smoothing_auto.h5", truth, None)
    assert score["registered_worst_frame_mean_mm"] == pytest.approx(worst["off"], abs=1e-4)

    # no jitter, two cycles: frames 10 and 20 equal frame 0 and are held there
    motion = phantom.organ_motion(organ, affine, "breathing", 21, 10)
    frames, out_affine = phantom.moving_frames(organ, affine, motion)
    seq, truth = known_motion_files(tmp_path, frames, out_affine, motion, name="still")
    worst = worst_frame_errors(seq, truth, quick_config(), "temporal_smoothing",
                               ("off", "auto"), tmp_path)
    assert worst["auto"] <= worst["off"] + 0.02  # measured 0.459 against 0.458
    traj = read_stage(tmp_path / "temporal_smoothing_auto.h5", "track")["trajectories"]
    for rest in (10, 20):
        assert np.linalg.norm(traj[rest] - traj[0], axis=1).mean() <= 1e-3


def test_a_handle_that_a_later_frame_alone_has_is_left_as_it_is(tmp_path):
    """Later frames get the reference frame's repair and no other: a tunnel through one
    frame's mask is not closed (a closing between thick slices can move the target by mm),
    and the mesh stays on the organ there."""
    import nibabel as nib

    from tests.conftest import ball, quick_config
    from tests.test_mesh import _euler

    organ = ball(40, 14.0)
    tunnel = organ.copy()
    tunnel[19:21, 19:21, :] = False  # a handle: genus 1
    assert _euler(tunnel) == 0
    frames = np.stack([organ, tunnel, organ], -1).astype(np.uint8)
    nib.save(nib.Nifti1Image(frames, np.eye(4)), str(tmp_path / "seq.nii.gz"))
    pipeline.track_stage(tmp_path / "seq.nii.gz", tmp_path / "t.h5", quick_config(), None,
                         None, None, False, False)
    stored = read_stage(tmp_path / "t.h5", "track")
    assert list(stored["diagnostics/repair_voxels"]) == [0, 0, 0]
    traj = stored["trajectories"]
    assert stored["error"][1] <= 0.5  # half a voxel from frame 1's own surface
    assert np.linalg.norm(traj[1] - traj[0], axis=1).mean() <= 0.5
    assert np.linalg.norm(traj[2] - traj[0], axis=1).mean() <= 0.05  # back at rest


def test_a_frame_whose_segmentation_failed_is_named(tmp_path, caplog):
    """A frame with only part of the organ segmented is tracked onto what it shows; the volume
    jump into and out of it is named in a warning."""
    import nibabel as nib

    from bladder4d import phantom
    from bladder4d.tracking.sequence import volume_jumps
    from tests.conftest import ball, quick_config

    assert volume_jumps([0, 1, 2, 3], [100.0, 120.0, 40.0, 90.0]) == [2, 3]
    # within 2x either way, but down and back up by half: one frame segmented wrongly
    assert volume_jumps([0, 2, 4], [100.0, 51.0, 101.0]) == [2]
    assert volume_jumps([0, 1, 2, 3], [100.0, 100.0, 130.0, 101.0]) == [2]  # a neighbour taken in
    # an organ emptying by a fifth a frame, or breathing by a tenth, is not named
    assert volume_jumps(list(range(5)), [100.0, 80.0, 64.0, 51.2, 41.0]) == []
    assert volume_jumps(list(range(5)), [100.0, 90.0, 100.0, 90.0, 100.0]) == []
    organ = ball(36, 11.0) | ball(36, 7.0, centre=(17.5, 17.5, 26.0))
    affine = np.diag([1.0, -1.0, 1.5, 1.0])
    frames, out_affine = phantom.moving_frames(
        organ, affine, phantom.organ_motion(organ, affine, "breathing", 5, 4))
    kept = frames[..., 2].copy()
    kept[..., :kept.shape[2] * 2 // 3] = 0  # only the top third of the organ segmented
    frames[..., 2] = kept
    nib.save(nib.Nifti1Image(frames, out_affine), str(tmp_path / "seq.nii.gz"))
    with caplog.at_level("WARNING", logger="bladder4d"):
        pipeline.track_stage(tmp_path / "seq.nii.gz", tmp_path / "t.h5", quick_config(), None,
                             None, None, False, False)
    assert ("more than 2x from the frame before, or more than 1.25x from both neighbours, at "
            "frame(s) 2, 3:") in caplog.text
    volume = read_stage(tmp_path / "t.h5", "track")["diagnostics/mask_volume"]
    assert volume[0] == pytest.approx(organ.sum() * 1.5, rel=0.02)
    assert volume[2] < volume[1] / 2 and volume[3] > 2 * volume[2]
    # the report names them too
    pipeline.feature_stage(tmp_path / "seq.nii.gz", tmp_path / "f.h5", quick_config(),
                           tmp_path / "t.h5", None, None, None, None, progress=False)
    pipeline.correlate_stage([tmp_path / "f.h5"], tmp_path / "c", "geodesic", 0, 1)
    page = html.unescape((tmp_path / "c" / "report.html").read_text())
    assert ("Mask volume jumps</th><td>more than 2x from the frame before, or more than 1.25x "
            "from both neighbours, at frame 2, frame 3: check their segmentation") in page
    assert "Frames cut by the field of view" not in page


def test_an_organ_moved_beyond_the_attachment_s_reach_is_followed(tmp_path, caplog):
    """A patient's move of 18 mm between frames (past the widest attachment kernel, 1.3
    radii of the organ) is followed whole: the affine start is tried from the move of the
    contour's centre too. And a mesh folded up on part of a frame's contour, whose own
    vertices lie on it, is named in a warning by the contour's distance to the mesh."""
    import nibabel as nib

    from bladder4d.geometry import TriangleSurface
    from bladder4d.io import open_sequence
    from bladder4d.mesh.surface import solid_surface
    from bladder4d.tracking.sequence import TrackState, contour_to_mesh, warn_frames
    from tests.conftest import quick_config

    grid = np.indices((64, 64, 64)).astype(float)

    def organ(shift_voxels):  # an ellipsoid of semi-axes 16 / 13.5 / 12 mm
        return ((grid[0] - 32) / 1.2) ** 2 + (grid[1] - 20 - shift_voxels) ** 2 \
            + ((grid[2] - 32) / 0.9) ** 2 <= 81

    affine = np.diag([1.5, 1.5, 1.5, 1.0])
    frames = np.stack([organ(12 if t == 2 else 0) for t in range(4)], -1).astype(np.uint8)
    nib.save(nib.Nifti1Image(frames, affine), str(tmp_path / "seq.nii.gz"))
    with caplog.at_level("WARNING", logger="bladder4d"):
        pipeline.track_stage(tmp_path / "seq.nii.gz", tmp_path / "t.h5", quick_config(), None,
                             None, None, False, False)
    track = read_stage(tmp_path / "t.h5", "track")
    moved = track["trajectories"]
    error = np.linalg.norm(moved[2] - moved[0] - [0.0, 18.0, 0.0], axis=1)
    assert error.mean() < 0.1  # measured 0.03 (without the centre's start: 15 mm, folded up)
    assert np.abs(moved[[1, 3]] - moved[0]).max() < 0.05  # back at rest
    assert "leaves part of the contour" not in caplog.text
    back = track["diagnostics/error_back"]
    assert abs(back[2] - back[0]) < 0.1

    # the mesh folded up on the side of frame 2's organ that frame 0's overlaps: its
    # vertices near that contour, the far side of the contour far from the mesh
    contour = TriangleSurface(*solid_surface(frames[..., 2] > 0, affine))
    folded = moved[0] + (moved[0].mean(0) + [0.0, 6.0, 0.0] - moved[0]) * 0.7
    state = TrackState()
    for t, vertices in enumerate([moved[0], moved[1], folded]):
        state.add(t, vertices, np.eye(4), np.zeros((1, 3)),
                  error_back=contour_to_mesh(contour, vertices, track["faces"]).mean(),
                  error=0.1)
    caplog.clear()
    with caplog.at_level("WARNING", logger="bladder4d"):
        warn_frames(state, open_sequence(tmp_path / "seq.nii.gz"))
    assert "1 frame(s) where the mesh leaves part of the contour" in caplog.text
    assert caplog.text.rstrip().endswith("2: a motion beyond the registration's reach, or a "
                                         "failed segmentation")


def test_frames_where_the_organ_leaves_the_field_of_view_are_named(tmp_path, caplog):
    """An organ that drifts out through the image's top face is cut there: those frames (and
    no others) are named in one warning and counted in the track file."""
    import nibabel as nib

    from bladder4d import phantom
    from bladder4d.mesh.surface import border_voxels
    from tests.conftest import ball, quick_config

    assert border_voxels(ball(12, 4.0)) == 0 and border_voxels(np.ones((3, 4, 5), bool)) == 54
    organ = ball(36, 11.0)
    affine = np.diag([1.0, 1.0, 1.5, 1.0])
    frames, out_affine = phantom.moving_frames(
        organ, affine, phantom.organ_motion(organ, affine, "large", 5, 8))
    top = [int(np.nonzero(frames[..., t].any((0, 1)))[0].max()) for t in range(5)]
    assert top[0] < top[-1]  # the drift lifts it
    frames = frames[:, :, : top[0] + 2]  # the field of view ends a slice above frame 0
    cut = [t for t in range(5) if frames[:, :, -1, t].any()]
    assert 0 not in cut and 4 in cut
    nib.save(nib.Nifti1Image(frames, out_affine), str(tmp_path / "seq.nii.gz"))
    with caplog.at_level("WARNING", logger="bladder4d"):
        pipeline.track_stage(tmp_path / "seq.nii.gz", tmp_path / "t.h5", quick_config(), None,
                             None, None, False, False)
    listed = ", ".join(map(str, cut))
    assert f"reaches the image border on {len(cut)} frame(s): {listed}: cut" in caplog.text
    assert "small for its voxels" not in caplog.text  # 8.4 voxels of 1.5 mm
    counted = read_stage(tmp_path / "t.h5", "track")["diagnostics/border_voxels"]
    assert [t for t in range(5) if counted[t] > 0] == cut
    # the report names them too
    pipeline.feature_stage(tmp_path / "seq.nii.gz", tmp_path / "f.h5", quick_config(),
                           tmp_path / "t.h5", None, None, None, None, progress=False)
    pipeline.correlate_stage([tmp_path / "f.h5"], tmp_path / "c", "geodesic", 0, 1)
    page = html.unescape((tmp_path / "c" / "report.html").read_text())
    named = re.findall(r"frame (\d+)", page.split("Frames cut by the field of view")[1]
                       .split("</td>")[0])
    assert [int(t) for t in named] == cut


def test_an_organ_small_for_its_slices_is_named(tmp_path, caplog):
    """A 12 mm ball on 3 mm slices (a ball's radius of 4 slices) is tracked with one warning
    that says so and how to check it, and its report says so too; the size is that of a ball
    of the organ's volume in largest voxel sides."""
    import nibabel as nib

    from bladder4d import phantom
    from bladder4d.geometry import voxels_across
    from tests.conftest import quick_config

    assert voxels_across(4 / 3 * np.pi * 12.0**3, np.array([1.0, 1.0, 3.0])) == pytest.approx(4)
    assert voxels_across(4 / 3 * np.pi * 12.0**3, np.array([2.0, 2.0, 2.0])) == pytest.approx(6)
    spacing = np.array([1.0, 1.0, 3.0])
    grid = np.indices((36, 36, 14)).astype(float)
    centre = np.array([17.5, 17.5, 6.5])
    organ = (((grid - centre[:, None, None, None]) * spacing[:, None, None, None]) ** 2
             ).sum(0) <= 12.0**2
    affine = np.diag([*spacing, 1.0])
    frames, out_affine = phantom.moving_frames(
        organ, affine, phantom.organ_motion(organ, affine, "breathing", 3, 4))
    nib.save(nib.Nifti1Image(frames, out_affine), str(tmp_path / "seq.nii.gz"))
    with caplog.at_level("WARNING", logger="bladder4d"):
        pipeline.track_stage(tmp_path / "seq.nii.gz", tmp_path / "t.h5", quick_config(), None,
                             None, None, False, False)
    warned = [r.getMessage() for r in caplog.records if "small for its voxels" in r.getMessage()]
    assert len(warned) == 1
    across = float(warned[0].split("a ball of its volume: ")[1].split(" voxels")[0])
    assert 3.7 < across < 4.3  # the mask's volume, near the ball's
    assert "of 3.0 mm in radius; under 5" in warned[0] and "`bladder4d phantom --from`" in warned[0]
    # the report says so too
    pipeline.feature_stage(tmp_path / "seq.nii.gz", tmp_path / "f.h5", quick_config(),
                           tmp_path / "t.h5", None, None, None, None, progress=False)
    pipeline.correlate_stage([tmp_path / "f.h5"], tmp_path / "c", "geodesic", 0, 1)
    page = (tmp_path / "c" / "report.html").read_text()
    assert "voxels of 3 mm in radius; under 5, small for its voxels" in page


def test_a_resumed_run_repairs_its_frames_as_an_uninterrupted_one(tmp_path):
    """A resumed run of a thick-slice kidney cleans its frames as a run that was not
    interrupted: the reference frame is cleaned first, and the later frames get its repair."""
    import nibabel as nib

    from bladder4d import config, phantom
    from scripts.bench_track_real import lattice

    cfg = config.load()
    cfg["track"]["checkpoint_every"] = 1
    mask, mask_affine = frog_organ(8, cfg)
    known = phantom.organ_motion(mask, mask_affine, "large", 5, 8)
    frames, affine = phantom.moving_frames(mask, mask_affine, known,
                                           grid_affine=lattice("flipped 1x1x2.5"))
    seq = tmp_path / "kidney.nii.gz"
    nib.save(nib.Nifti1Image(frames, affine), str(seq))
    pipeline.mesh_stage(seq, tmp_path / "mesh.h5", cfg, 0, None, None)
    pipeline.track_stage(seq, tmp_path / "full.h5", cfg, tmp_path / "mesh.h5", "0:5", None,
                         False, False)
    pipeline.track_stage(seq, tmp_path / "part.h5", cfg, tmp_path / "mesh.h5", "0:3", None,
                         False, False)
    (tmp_path / "part.h5").rename(tmp_path / "resumed.h5.partial")
    pipeline.track_stage(seq, tmp_path / "resumed.h5", cfg, tmp_path / "mesh.h5", "0:5", None,
                         True, False)
    full = read_stage(tmp_path / "full.h5", "track")["trajectories"]
    resumed = read_stage(tmp_path / "resumed.h5", "track")["trajectories"]
    assert np.allclose(full, resumed, atol=1e-6)


def test_closed_form_backward_of_the_geodesic_with_jacobians_equals_autograd():
    from bladder4d.tracking.kernels import gaussian
    from bladder4d.tracking.shooting import JacobianRHS

    gen = torch.Generator().manual_seed(3)
    q = (torch.randn(25, 3, generator=gen, dtype=torch.float64) * 5).requires_grad_()
    mu = torch.randn(25, 3, generator=gen, dtype=torch.float64).requires_grad_()
    x = (torch.randn(18, 3, generator=gen, dtype=torch.float64) * 5).requires_grad_()
    jac = (torch.eye(3, dtype=torch.float64)
           + 0.3 * torch.randn(18, 3, 3, generator=gen, dtype=torch.float64)).requires_grad_()
    ours = JacobianRHS.apply(q, mu, x, jac, 6.0)
    g = gaussian(x, q, 6.0)
    diff = x[:, None, :] - q[None, :, :]                                    # (M, N, 3)
    grad_v = (-2.0 / 36.0) * torch.einsum("mn,ni,mnj->mij", g, mu, diff)
    plain = (*hamiltonian_rhs(q, mu, 6.0), g @ mu, grad_v @ jac)
    _assert_same_values_and_gradients(ours, plain, (q, mu, x, jac), gen)


def test_length_scales_never_fall_below_the_voxel_scale():
    from bladder4d.mesh import QuadMesh
    from bladder4d.tracking.sequence import (
        ATTACHMENT_VOXELS,
        KERNEL_EDGES,
        KERNEL_GROWTH,
        KERNEL_VOXELS,
        tracking_scales,
    )
    from tests.conftest import cube

    mesh = QuadMesh(*cube(edge=2.0))  # 2 mm edges
    options = {"kernel_width": 0.0, "attachment_width": 4.0, "cell": 3.0, "max_cells": 1500}
    fine = tracking_scales(mesh, voxel_mm=1.0, **options)
    # on a fine grid the scales follow the mesh: 0.85 edges and KERNEL_EDGES edges
    assert fine["attachment_width_mm"] == pytest.approx(0.85 * 2.0)
    assert fine["kernel_width_mm"] == pytest.approx(KERNEL_EDGES * 2.0)
    assert fine["attachment_cell_mm"] == pytest.approx(3.0 * 1.7 / 4.0)
    thick = tracking_scales(mesh, voxel_mm=3.0, **options)  # the same organ on 3 mm slices
    assert thick["attachment_width_mm"] == pytest.approx(ATTACHMENT_VOXELS * 3.0)
    assert thick["attachment_cell_mm"] == pytest.approx(3.0 * 3.0 / 4.0)
    # the kernel: raised to KERNEL_VOXELS voxels (2 mm voxels: 8 mm, above 3.5 edges' 7) ...
    assert KERNEL_VOXELS * 2.0 < KERNEL_GROWTH * KERNEL_EDGES * 2.0
    assert tracking_scales(mesh, voxel_mm=2.0, **options)["kernel_width_mm"] == pytest.approx(
        KERNEL_VOXELS * 2.0)
    # ... but by at most KERNEL_GROWTH times its own (3 mm voxels: 10.5 mm, not 12)
    assert KERNEL_VOXELS * 3.0 > KERNEL_GROWTH * KERNEL_EDGES * 2.0
    assert thick["kernel_width_mm"] == pytest.approx(KERNEL_GROWTH * KERNEL_EDGES * 2.0)
    # the finest attachment at the voxel floor (a warm start then takes the coarse level too)
    assert thick["at_voxel_scale"] and not fine["at_voxel_scale"]
    # a kernel width the user chose is kept
    assert tracking_scales(mesh, voxel_mm=3.0, **{**options, "kernel_width": 5.0})[
        "kernel_width_mm"] == 5.0


def _thick_slice_sequence(tmp_path, organ, affine, motion, slice_mm, period=8):
    """Five frames of a known motion of ``organ`` (``period`` frames a cycle) resampled onto
    oblique slices of 0.9 x 0.9 x ``slice_mm``."""

    from bladder4d import phantom
    from bladder4d.geometry import rotation

    grid = np.eye(4)
    grid[:3, :3] = rotation([0.3, -1.0, 0.5], 35) @ np.diag([0.9, 0.9, slice_mm])
    known = phantom.organ_motion(organ, affine, motion, 5, period)
    frames, out_affine = phantom.moving_frames(organ, affine, known, grid_affine=grid)
    return known_motion_files(tmp_path, frames, out_affine, known)


def test_thick_slices_are_tracked_on_interpolated_contours_and_rest_is_rest(tmp_path):
    """On 4 mm slices the contours are drawn on a finer grid (interpolated between slices);
    they are built alike for every frame, so a frame equal to frame 0 still registers to
    the identity."""
    from tests.conftest import ball, quick_config

    organ = ball(36, 11.0) | ball(36, 7.0, centre=(17.5, 17.5, 26.0))  # a domed ball
    seq, _ = _thick_slice_sequence(tmp_path, organ, np.eye(4), "breathing", 4.0, period=4)
    cfg = quick_config()
    assert cfg["track"]["resample_ratio"] == 2.0  # 4 mm against 0.9 mm: resampled
    pipeline.track_stage(seq, tmp_path / "t.h5", cfg, None, None, None, False, False)
    traj = read_stage(tmp_path / "t.h5", "track")["trajectories"]
    assert np.linalg.norm(traj[2] - traj[0], axis=1).mean() > 1.0  # it moves in between
    assert np.linalg.norm(traj[4] - traj[0], axis=1).mean() <= 0.05  # and comes back


def test_a_real_organ_on_4mm_slices_is_tracked_better_on_interpolated_contours(tmp_path):
    """The frog brain (genus 0) under breathing-like motion on oblique 0.9 x 0.9 x 4 mm
    slices: with contours interpolated between slices, the worst-frame mean vertex error is
    lower than with the staircase contours of the image grid. (The 0.5 mm breathing goal
    is not asserted: this case lands at 0.491-0.507 mm by the CPU's round-off and the
    thread count, at the goal's edge; docs/accuracy.md.)"""
    from bladder4d import config

    cfg = config.load()
    mask, mask_affine = frog_organ(2, cfg)
    seq, truth = _thick_slice_sequence(tmp_path, mask, mask_affine, "breathing", 4.0)
    worst = worst_frame_errors(seq, truth, cfg, "resample_ratio", (2.0, 0.0), tmp_path)
    assert worst[2.0] < worst[0.0]


def test_segments_in_worker_processes_give_the_results_of_one_process(phantom_files, tmp_path):
    """Anchored segments started afresh: two worker processes, one process, and a resume
    whose checkpoint holds only a later segment's frames all give the same numbers."""
    seq, _, cfg = phantom_files
    cfg = {k: dict(v) for k, v in cfg.items()}
    cfg["track"].update(segment_frames=2, checkpoint_every=1)
    mesh_h5 = tmp_path / "mesh.h5"
    pipeline.mesh_stage(seq, mesh_h5, cfg, 0, None, None)
    one, two = tmp_path / "one.h5", tmp_path / "two.h5"
    pipeline.track_stage(seq, one, cfg, mesh_h5, "0:5", None, False, False, workers=1)
    pipeline.track_stage(seq, two, cfg, mesh_h5, "0:5", None, False, False, workers=2)
    a, b = read_stage(one, "track"), read_stage(two, "track")
    assert list(b["frames"]) == [0, 1, 2, 3, 4]
    assert np.array_equal(a["trajectories"], b["trajectories"])
    assert np.array_equal(a["momenta"], b["momenta"]) and a["momenta"].shape[0] == 5
    # the momenta live at the vertices named in the file (the cap's count of them)
    assert np.array_equal(a["control_vertices"], b["control_vertices"])
    assert a["momenta"].shape[1] == len(a["control_vertices"]) == min(
        cfg["track"]["max_controls"], a["trajectories"].shape[1])
    assert np.abs(a["trajectories"][3] - a["trajectories"][0]).max() > 0.1  # it moved

    # a checkpoint with frames 0, 3 and 4 (the second segment finished first)
    from bladder4d.io import write_stage

    part = {k: a[k] for k in ("faces", "affine", "grid_shape")}
    rows = [0, 3, 4]
    for key in ("frames", "time", "error", "affine_start", "momenta"):
        part[key] = a[key][rows]
    part["trajectories"] = a["trajectories_registered"][rows]  # a checkpoint's: unsmoothed
    for key, values in a.data.items():
        if key.startswith("diagnostics/") and key != "diagnostics/temporal_shift":
            part[key] = values[rows]
    partial = tmp_path / "resumed.h5.partial"
    write_stage(partial, "track", part, config=cfg, sources=[seq, mesh_h5],
                attrs={"mesh_quality": a.attrs["mesh_quality"]}, units={"time": "s"})
    pipeline.track_stage(seq, tmp_path / "resumed.h5", cfg, mesh_h5, "0:5", None, True,
                         False, workers=2)
    resumed = read_stage(tmp_path / "resumed.h5", "track")
    assert np.array_equal(resumed["trajectories"], a["trajectories"])
    assert np.array_equal(resumed["control_vertices"], a["control_vertices"])
    assert np.array_equal(resumed["diagnostics/seconds"][rows], a["diagnostics/seconds"][rows])


def test_a_worker_process_error_is_the_stage_error(phantom_files, tmp_path):
    """A frame that fails in a worker (here: a third value, as in a label map) stops the stage
    with its own message and leaves no output."""
    import nibabel as nib

    seq, _, cfg = phantom_files
    cfg = {k: dict(v) for k, v in cfg.items()}
    cfg["track"]["segment_frames"] = 2
    image = nib.load(str(seq))
    data = np.asarray(image.dataobj).copy()
    inside = np.argwhere(data[..., 4] > 0)[0]
    data[(*inside, 4)] = 2
    broken = tmp_path / "broken.nii.gz"
    nib.save(nib.Nifti1Image(data, image.affine, image.header), str(broken))
    pipeline.mesh_stage(broken, tmp_path / "mesh.h5", cfg, 0, None, None)
    with pytest.raises(BadInput, match="frame 4"):
        pipeline.track_stage(broken, tmp_path / "t.h5", cfg, tmp_path / "mesh.h5", "0:6",
                             None, False, False, workers=2)
    assert not (tmp_path / "t.h5").exists()


def test_an_empty_frame_is_left_out_and_named(phantom_files, tmp_path, caplog):
    """A frame whose mask is empty (a segmentation that failed there) is left out with a
    warning naming it, in one process and in worker processes alike, and the frames after
    it are tracked; the frame after it starts afresh, in both. An empty reference frame
    stops the stage."""
    import nibabel as nib

    from bladder4d import phantom

    seq, truth, cfg = phantom_files
    cfg = {k: dict(v) for k, v in cfg.items()}
    cfg["track"]["segment_frames"] = 3
    image = nib.load(str(seq))
    data = np.asarray(image.dataobj).copy()
    data[..., 2] = 0
    holed = tmp_path / "holed.nii.gz"
    nib.save(nib.Nifti1Image(data, image.affine, image.header), str(holed))
    pipeline.mesh_stage(holed, tmp_path / "mesh.h5", cfg, 0, None, None)
    runs = {}
    for workers in (1, 2):
        out = tmp_path / f"t{workers}.h5"
        with caplog.at_level("WARNING", logger="bladder4d"):
            pipeline.track_stage(holed, out, cfg, tmp_path / "mesh.h5", "0:7", None, False,
                                 False, workers=workers)
        assert any("empty frame(s) left out" in r.getMessage() and ": 2:" in r.getMessage()
                   for r in caplog.records)
        caplog.clear()
        runs[workers] = read_stage(out, "track")
        assert list(runs[workers]["frames"]) == [0, 1, 3, 4, 5, 6]
        assert list(runs[workers]["skipped_frames"]) == [2]
    assert np.array_equal(runs[1]["trajectories"], runs[2]["trajectories"])
    # the truth is of the sequence before its frame 2 was emptied: its motion, read directly
    motion = phantom.Motion.from_arrays(read_stage(truth, "phantom_truth").data)
    traj = runs[1]["trajectories"]
    true = np.stack([motion.forward(traj[0], int(t)) for t in runs[1]["frames"]])
    assert np.linalg.norm(traj - true, axis=-1).mean(1).max() <= 0.5
    # `run` takes a track with a frame left out for current, not for one of other frames
    for expected in ("computed", "skipped (up to date)"):
        summary = pipeline.run_all(holed, tmp_path / "run", cfg, None, False, progress=False,
                                   frames_text="0:4")
        assert summary["stages"]["track"] == expected and summary["frames"] == 3
    with pytest.raises(BadInput, match="frame 2 is empty"):
        pipeline.track_stage(holed, tmp_path / "t3.h5", cfg, None, "2:5", None, False,
                             False)
    assert not (tmp_path / "t3.h5").exists()


def test_segments_of_the_anchored_tracking():
    from bladder4d.tracking.sequence import segment_jobs

    assert segment_jobs(range(6), 2) == [[0, 1, 2], [0, 3, 4], [0, 5]]
    assert segment_jobs(range(6), 0) == [[0, 1, 2, 3, 4, 5]]  # 0: one chain
    assert segment_jobs([3, 5, 7], 10) == [[3, 5, 7]]


def test_a_wall_around_a_lumen_is_tracked_as_the_organ_it_bounds(tmp_path):
    """An open, porous shell (a hollow organ labelled by its wall): the mesh and every
    frame's target are the wall with its lumen filled, the breathing motion is tracked about
    as well as the same motion of the solid the wall bounds, and back to rest at the end of
    the cycle."""

    from bladder4d import phantom
    from tests.conftest import quick_config
    from tests.test_mesh import _porous_shell

    wall, solid = _porous_shell()
    affine = np.diag([1.0, -1.0, 1.5, 1.0])
    motion = phantom.organ_motion(solid, affine, "breathing", 5, 4)
    # one mesh, the wall's, for both: which of Instant Meshes' extractions a surface gets
    # changes the tracking error of an organ this small by up to 0.09 mm (docs/choices.md)
    mesh = tmp_path / "mesh.h5"
    worst = {}
    for name, organ in (("wall", wall), ("solid", solid)):
        frames, out_affine = phantom.moving_frames(organ, affine, motion)
        seq, _ = known_motion_files(tmp_path, frames, out_affine, motion, name,
                                    f"{name}_truth")
        if name == "wall":
            pipeline.mesh_stage(seq, mesh, quick_config(), 0, None, None)
        pipeline.track_stage(seq, tmp_path / f"{name}.h5", quick_config(), mesh, None, None,
                             False, False)
        stored = read_stage(tmp_path / f"{name}.h5", "track")
        if name == "wall":  # every frame's lumen filled
            walls = frames.astype(bool).sum(axis=(0, 1, 2))
            assert (stored["diagnostics/repair_voxels"] > 0.5 * walls).all()
        traj = stored["trajectories"]
        assert np.linalg.norm(traj[4] - traj[0], axis=1).mean() <= 0.05
        score = pipeline.score_stage(tmp_path / f"{name}.h5", tmp_path / f"{name}_truth.h5",
                                     None)
        worst[name] = max(score["per_frame_mean_mm"])
    assert abs(worst["wall"] - worst["solid"]) <= 0.1


def test_spread_vertices_cover_the_mesh_evenly():
    """Farthest-point sampling: the chosen vertices lie at least as far apart as the
    farthest vertex lies from them (brute force), the same subset for the same vertices,
    every vertex when there are no more than asked."""
    from bladder4d.tracking.register import spread_vertices

    rng = np.random.default_rng(3)
    points = rng.normal(size=(1500, 3))
    points = 20.0 * points / np.linalg.norm(points, axis=1, keepdims=True)  # a 20 mm sphere
    for count in (40, 300):
        chosen = spread_vertices(points, count)
        assert len(chosen) == count and np.all(np.diff(chosen) > 0)
        assert np.array_equal(chosen, spread_vertices(points.copy(), count))
        apart = np.linalg.norm(points[chosen, None] - points[None, chosen], axis=-1)
        np.fill_diagonal(apart, np.inf)
        covered = np.linalg.norm(points[:, None] - points[None, chosen], axis=-1).min(1)
        assert apart.min() >= covered.max() > 0
        # evenly: a sphere of area A holds about A / (pi r^2 / 4) discs of radius r / 2
        assert covered.max() < 2.5 * np.sqrt(4 * np.pi * 20.0**2 / (np.pi * count))
    assert np.array_equal(spread_vertices(points[:30], 40), np.arange(30))


def test_a_fine_mesh_tracks_with_a_subset_of_its_vertices_as_controls(phantom_files):
    """A fine mesh (about 1,000 vertices) of the phantom tracked with momenta on the default
    cap of its vertices (150) and on every vertex: the same vertex error against the known
    motion within 0.05 mm, within the phantom's goal."""
    from bladder4d import config
    from bladder4d.config import track_options
    from bladder4d.io import open_sequence
    from bladder4d.mesh.build import mesh_mask
    from bladder4d.phantom import Motion
    from bladder4d.tracking.sequence import track_frames

    seq_path, truth_path, cfg = phantom_files
    seq = open_sequence(seq_path)
    mesh, _ = mesh_mask(seq.frame(0), seq.affine, vertices=1000)
    motion = Motion.from_arrays(read_stage(truth_path, "phantom_truth").data)
    frames = [0, 1, 2, 3]  # to the breathing cycle's peak
    errors, controls = {}, {}
    cap = config.load()["track"]["max_controls"]
    for most in (cap, 10_000):
        options = {**track_options(config.load()), "max_controls": most}
        del options["temporal_smoothing"]  # track_sequence's, after every frame
        state = track_frames(seq, mesh, frames, **options).ordered()
        truth = np.stack([motion.forward(mesh.vertices, t) for t in frames])
        errors[most] = np.linalg.norm(state.positions - truth, axis=-1).mean(1).max()
        controls[most] = len(state.control_vertices)
    assert controls[cap] == cap and controls[10_000] == len(mesh.vertices) > 800
    assert abs(errors[cap] - errors[10_000]) < 0.05
    assert errors[cap] < 0.5
