"""The smoothing of tracked trajectories over time (bladder4d.tracking.temporal)."""

import numpy as np
import pytest

from bladder4d.tracking.temporal import difference_matrix, smooth_over_time


def _trajectories(signal: np.ndarray, n: int = 30, seed: int = 0) -> np.ndarray:
    """(T, n, 3) mm: each vertex coordinate the signal (T,) times its own random scale."""
    scale = np.random.default_rng(seed).normal(size=(1, n, 3))
    return signal[:, None, None] * scale


def test_divided_differences_vanish_on_polynomials_below_their_order_with_gaps():
    times = np.array([0, 1, 2, 4, 5, 6, 9, 10], dtype=float)  # frames left out
    for order in (1, 2, 3):
        d = difference_matrix(times, order)
        assert d.shape == (len(times) - order, len(times))
        for degree in range(order):
            np.testing.assert_allclose(d @ times**degree, 0.0, atol=1e-12)
        # the order's own power has a constant divided difference (order! on unit steps)
        step = d @ times**order
        np.testing.assert_allclose(step, step[0], rtol=1e-12)
    np.testing.assert_allclose(difference_matrix(np.arange(6.0), 2).toarray()[0],
                               [1, -2, 1, 0, 0, 0])


def test_a_quadratic_motion_is_kept_exactly_at_any_strength():
    t = np.arange(25, dtype=float)
    y = _trajectories(0.01 * (t - 3) ** 2 + 0.2 * t)
    for strength in (0.1, 10.0, 1e4):
        out = smooth_over_time(y, strength=strength)
        np.testing.assert_allclose(out.trajectories, y, atol=1e-8)


def test_jitter_about_a_smooth_motion_is_removed():
    rng = np.random.default_rng(1)
    t = np.arange(41, dtype=float)
    truth = _trajectories(3.0 * np.sin(np.pi * t / 20) ** 2)
    noisy = truth + rng.normal(scale=0.2, size=truth.shape)
    noisy[0] = truth[0]
    out = smooth_over_time(noisy)
    raw = np.linalg.norm(noisy - truth, axis=-1).mean()
    smoothed = np.linalg.norm(out.trajectories - truth, axis=-1).mean()
    assert out.strength > 0 and out.dof < 25
    assert smoothed < 0.6 * raw
    np.testing.assert_allclose(out.shift_mm, np.linalg.norm(out.trajectories - noisy,
                                                           axis=-1).mean(1))


def test_a_motion_faster_than_cross_validation_can_tell_is_kept_by_the_across_limit():
    # a ball breathing radially at 3 frames a cycle: to cross-validation as rough as jitter
    rng = np.random.default_rng(4)
    directions = rng.normal(size=(200, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    t = np.arange(40, dtype=float)
    radius = 20.0 + 2.0 * np.sin(np.pi * t / 3) ** 2
    truth = radius[:, None, None] * directions
    jitter = rng.normal(scale=0.1, size=truth.shape)
    jitter -= (jitter * directions).sum(-1, keepdims=True) * directions  # along the surface
    jitter[0] = 0
    tracked = truth + jitter
    normals = np.broadcast_to(directions, truth.shape)
    error = lambda out: np.linalg.norm(out.trajectories - truth, axis=-1).mean()  # noqa: E731
    flattened = smooth_over_time(tracked)
    assert error(flattened) > 0.5  # what the limit is there for
    kept = smooth_over_time(tracked, normals=normals, across_limit_mm=0.05)
    assert error(kept) <= np.linalg.norm(jitter, axis=-1).mean() + 1e-9
    across = np.abs(((kept.trajectories - tracked) * normals).sum(-1)).mean()
    assert across <= 0.05


def test_held_frames_and_the_first_keep_their_positions():
    rng = np.random.default_rng(2)
    t = np.arange(30, dtype=float)
    y = _trajectories(np.sin(np.pi * t / 10) ** 2) + rng.normal(scale=0.3, size=(30, 30, 3))
    held = np.zeros(30, dtype=bool)
    held[[10, 20]] = True
    out = smooth_over_time(y, held=held, strength=5.0)
    for frame in (0, 10, 20):
        np.testing.assert_array_equal(out.trajectories[frame], y[frame])
        assert out.shift_mm[frame] == 0.0
    assert out.shift_mm[1:10].min() > 0


def test_too_few_frames_are_returned_as_they_are():
    y = np.random.default_rng(3).normal(size=(4, 5, 3))
    out = smooth_over_time(y)
    np.testing.assert_array_equal(out.trajectories, y)
    assert out.strength == 0.0


@pytest.mark.parametrize("gap", [2, 3])
def test_a_frame_left_out_is_a_gap_in_time(gap):
    # a motion linear in time with one frame missing stays linear: the gap counts
    times = np.concatenate([np.arange(10), np.arange(10, 20) + gap - 1]).astype(float)
    y = _trajectories(0.3 * times)
    out = smooth_over_time(y, times=times, strength=100.0, order=2)
    np.testing.assert_allclose(out.trajectories, y, atol=1e-8)


def test_frames_taken_every_few_are_smoothed_as_consecutive_ones():
    rng = np.random.default_rng(5)
    t = np.arange(41, dtype=float)
    y = _trajectories(np.sin(np.pi * t / 20) ** 2) + rng.normal(scale=0.2, size=(41, 30, 3))
    every = smooth_over_time(y)
    stepped = smooth_over_time(y, times=5 * t)  # --frames 0:205:5
    np.testing.assert_allclose(stepped.trajectories, every.trajectories, atol=1e-12)
    assert stepped.strength == every.strength


def test_a_frame_whose_volume_jumps_is_left_out_of_the_smoothing():
    """A failed segmentation (its mask volume tripled for one frame) is kept as it was
    registered and does not spill into its neighbours."""
    from bladder4d.mesh.build import mesh_mask
    from bladder4d.tracking.sequence import TrackState, smoothed_over_time, volume_outliers
    from tests.conftest import ball

    mesh, _ = mesh_mask(ball(30, 10.0), np.eye(4), vertices=200)
    rng = np.random.default_rng(6)
    t = np.arange(21)
    scale = 1 + 0.1 * np.sin(np.pi * t / 20) ** 2
    centre = mesh.vertices.mean(0)
    jitter = rng.normal(scale=0.1, size=(21, *mesh.vertices.shape))
    jitter[0] = 0
    traj = [centre + (mesh.vertices - centre) * s + j for s, j in zip(scale, jitter, strict=True)]

    def state(failed: bool) -> TrackState:
        tracked, volumes = [v.copy() for v in traj], list(1000.0 * scale**3)
        if failed:  # frame 10 segmented wrongly: tracked 5 mm off, its volume tripled
            tracked[10] = tracked[10] + 5.0
            volumes[10] *= 3
        n = len(t)
        return TrackState(list(t), tracked, {"attachment": [0.0] + [0.01] * (n - 1),
                                             "error": [0.0] + [0.2] * (n - 1),
                                             "mask_volume": volumes},
                          [np.zeros((1, 3))] * n, [np.eye(4)] * n)

    # the failed frame stands out from its neighbours' volumes; the frame after it does not
    assert list(np.nonzero(volume_outliers(state(True).diagnostics["mask_volume"]))[0]) == [10]
    clean, failed = smoothed_over_time(state(False), mesh), smoothed_over_time(state(True), mesh)
    assert clean.temporal["strength"] > 0
    np.testing.assert_array_equal(failed.trajectories[10], failed.registered[10])
    assert failed.diagnostics["temporal_shift"][10] == 0.0
    for k in (9, 11):
        moved = np.linalg.norm(failed.trajectories[k] - clean.trajectories[k], axis=1).mean()
        assert moved < 0.05
    # smoothed with the others, the failed frame would pull its neighbours off
    spilled = smooth_over_time(np.stack(state(True).trajectories),
                               strength=clean.temporal["strength"])
    assert np.linalg.norm(spilled.trajectories[9] - clean.trajectories[9], axis=1).mean() > 0.3


def test_the_effective_frames_are_those_of_every_frame_or_none(monkeypatch):
    """The effective free frames come from the cross-validation's penalty only where it saw
    every frame: a longer sequence (here, with the bound at 40 frames, 60 frames of which 30
    are held, so that the free ones alone fit the bound) gets NaN, not the first frames'
    count; within the bound they equal the trace of the smoother's hat matrix."""
    import bladder4d.tracking.temporal as temporal

    rng = np.random.default_rng(3)
    t = np.arange(60, dtype=float)
    noisy = _trajectories(np.sin(np.pi * t / 20) ** 2) + rng.normal(scale=0.1, size=(60, 30, 3))
    held = np.zeros(60, dtype=bool)
    held[30:] = True
    inside = smooth_over_time(noisy[:40], held=held[:40])
    free = ~held[:40]
    free[0] = False  # the first frame is always held
    d = difference_matrix(t[:40], 3)[:, free].toarray()  # the free frames' penalty
    hat = np.linalg.inv(np.eye(int(free.sum())) + inside.strength * d.T @ d)
    assert inside.strength > 0 and inside.dof == pytest.approx(np.trace(hat), rel=1e-9)
    monkeypatch.setattr(temporal, "MAX_SELECTION_FRAMES", 40)
    assert np.isnan(smooth_over_time(noisy, held=held).dof)
