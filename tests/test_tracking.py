import numpy as np
import pytest
import torch

from bladder4d import pipeline
from bladder4d.errors import BadInput
from bladder4d.io import read_stage
from bladder4d.tracking import hamiltonian, hamiltonian_rhs, shoot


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
    from bladder4d.tracking.shooting import GeodesicRHS

    gen = torch.Generator().manual_seed(2)
    q = (torch.randn(30, 3, generator=gen, dtype=torch.float64) * 5).requires_grad_()
    mu = torch.randn(30, 3, generator=gen, dtype=torch.float64).requires_grad_()
    x = (torch.randn(20, 3, generator=gen, dtype=torch.float64) * 5).requires_grad_()
    ours = GeodesicRHS.apply(q, mu, x, 6.0)
    plain = (*hamiltonian_rhs(q, mu, 6.0), gaussian(x, q, 6.0) @ mu)
    cotangents = [torch.randn(o.shape, generator=gen, dtype=torch.float64) for o in ours]
    grads = [torch.autograd.grad(sum((o * c).sum() for o, c in zip(outs, cotangents,
                                                                    strict=True)), (q, mu, x))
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
    """The issue's goals on the quick phantom (12 frames, two cycles of 6)."""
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
    exact = Target.from_surface(verts, tris, 4.0, torch.float64)
    summed = Target.from_surface(verts, tris, 4.0, torch.float64, cell=2.0)
    assert len(summed.cell_centres) < len(exact.cell_centres) / 3
    # the unoriented varifold self-product by its definition, in numpy
    c, n = exact.centres.numpy(), exact.normals.numpy()
    k = np.exp(-((c[:, None] - c[None]) ** 2).sum(-1) / 4.0**2)
    norms = np.linalg.norm(n, axis=1)
    direct = (k * (n @ n.T) ** 2 / np.outer(norms, norms)).sum()
    assert exact.self_varifold == pytest.approx(direct, rel=1e-10)
    assert summed.self_varifold == pytest.approx(direct, rel=0.01)
    # a moved source: the summary changes the distance by little
    moved = torch.as_tensor(verts * 1.05 + 0.3)
    faces = torch.as_tensor(tris)
    d_exact, d_summed = float(varifold(moved, faces, exact)), float(varifold(moved, faces, summed))
    assert d_summed == pytest.approx(d_exact, rel=0.03)
    assert float(varifold(exact.points, faces, exact)) == pytest.approx(0.0, abs=1e-9)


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
    # the self term (one tensor on both sides) sums both sides' gradients
    c, t = args[0], args[1]
    ours = torch.autograd.grad(VarifoldProduct.apply(c, t, c, t, 4.0), (c, t))
    reference = torch.autograd.grad(plain(c, t, c, t), (c, t))
    for a, b in zip(ours, reference, strict=True):
        assert torch.allclose(a, b, rtol=0, atol=1e-10 * float(b.abs().max()))
