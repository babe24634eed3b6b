"""The array API: the four stages without files or click, on a known motion."""

import subprocess
import sys

import numpy as np

import bladder4d


def moving_ellipsoid(shifts_mm, spacing=(1.0, 1.0, 1.5), shape=(48, 44, 30)):
    """(X, Y, Z, T) masks of an ellipsoid moved by ``shifts_mm`` (T, 3), and the affine."""
    affine = np.diag([*spacing, 1.0])
    affine[:3, 3] = -(np.array(shape) - 1) / 2 * np.array(spacing)
    ijk = np.indices(shape).reshape(3, -1).T
    world = ijk * np.array(spacing) + affine[:3, 3]
    frames = [(((world - s) / np.array([14.0, 11.0, 9.0])) ** 2).sum(1).reshape(shape) <= 1
              for s in np.asarray(shifts_mm)]
    return np.stack(frames, -1), affine


def test_the_four_stages_on_arrays():
    shifts = np.array([[0.0, 0.0, 0.0], [1.5, -1.0, 0.5], [3.0, -2.0, 1.0]])
    masks, affine = moving_ellipsoid(shifts)
    mesh, record = bladder4d.mesh_mask(masks[..., 0], affine, vertices=200)
    assert mesh.is_closed_manifold and record["surface_distance_mean_mm"] < 0.5
    tracked = bladder4d.track(masks, affine, mesh)
    moved = tracked.positions - mesh.vertices
    # a translation: every vertex moves by the shift (within a fraction of a voxel)
    assert np.abs(moved.mean(1) - shifts).max() < 0.3
    assert np.linalg.norm(moved - shifts[:, None], axis=-1).mean(1).max() < 0.5
    assert tracked.scales["kernel_width_mm"] > tracked.scales["attachment_width_mm"] > 0
    features = [bladder4d.geodesic_feature(masks[..., t], affine, v)
                for t, v in enumerate(tracked.positions)]
    f = np.stack([x["geodesic"] for x in features])
    assert np.isfinite(f).all() and features[0]["radius"] > 0
    r = bladder4d.correlate(f)
    assert r[0] == 1.0 and (r[1:] > 0.98).all()  # a rigid shift keeps the feature map


def test_the_library_imports_without_click():
    code = ("import sys, bladder4d; bladder4d.mesh_mask; bladder4d.track; "
            "bladder4d.geodesic_feature; bladder4d.correlate; "
            "assert 'click' not in sys.modules, 'click imported'")
    subprocess.run([sys.executable, "-c", code], check=True)
