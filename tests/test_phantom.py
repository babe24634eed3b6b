import numpy as np

from bladder4d import phantom
from bladder4d.geometry import TriangleSurface
from bladder4d.io import open_sequence, read_stage
from bladder4d.mesh import mask_surface
from tests.conftest import quick_config


def test_truth_maps_frame0_surface_onto_every_frame_within_one_voxel(phantom_files):
    seq_path, truth_path, _ = phantom_files
    seq = open_sequence(seq_path)
    motion = phantom.Motion.from_arrays(read_stage(truth_path, "phantom_truth").data)
    v0, _ = mask_surface(seq.frame(0), seq.affine)
    moved_somewhere = False
    for t in range(seq.n_frames):
        surface = TriangleSurface(*mask_surface(seq.frame(t), seq.affine))
        mapped = motion.forward(v0, t)
        assert surface.distance(mapped).max() <= 1.0, t
        moved_somewhere |= surface.distance(v0).max() > 1.0
    assert moved_somewhere  # the motion is large enough that the identity would fail


def test_inverse_motion_is_exact():
    motion = phantom.make_motion(quick_config()["phantom"])
    pts = np.random.default_rng(1).uniform(-20, 20, (200, 3))
    for t in range(motion.n_frames):
        assert np.abs(motion.forward(motion.inverse(pts, t), t) - pts).max() < 1e-6


def test_same_seed_same_bytes(tmp_path):
    from bladder4d import pipeline

    cfg = quick_config()
    cfg["phantom"].update(frames=2, noise=0.3, seed=4)
    pipeline.make_phantom(tmp_path / "a.nii.gz", tmp_path / "a.h5", cfg)
    pipeline.make_phantom(tmp_path / "b.nii.gz", tmp_path / "b.h5", cfg)
    assert (tmp_path / "a.nii.gz").read_bytes() == (tmp_path / "b.nii.gz").read_bytes()
    cfg["phantom"]["seed"] = 5
    pipeline.make_phantom(tmp_path / "c.nii.gz", tmp_path / "c.h5", cfg)
    assert (tmp_path / "a.nii.gz").read_bytes() != (tmp_path / "c.nii.gz").read_bytes()
