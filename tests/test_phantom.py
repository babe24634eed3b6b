import numpy as np
import pytest
from scipy import ndimage
from scipy.linalg import polar

from bladder4d import phantom
from bladder4d.geometry import TriangleSurface
from bladder4d.io import open_sequence, read_stage
from bladder4d.io.nifti import apply_affine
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


def _ellipsoid_organ() -> np.ndarray:
    """A (40, 36, 30) bool ellipsoid of semi-axes 13 / 9 / 8 voxels."""
    organ = np.zeros((40, 36, 30), dtype=bool)
    g = np.indices(organ.shape).astype(float)
    organ[(((g[0] - 20) / 13) ** 2 + ((g[1] - 18) / 9) ** 2 + ((g[2] - 15) / 8) ** 2) <= 1] = True
    return organ


def test_known_motion_of_a_mask_maps_its_surface_onto_every_frame(tmp_path):
    """`phantom --from`: drift, twist and push; an oblique grid of thick slices; the truth
    carries the frame-0 surface onto each frame's surface within a voxel."""
    from bladder4d.mesh.surface import solid_surface

    organ = _ellipsoid_organ()
    affine = np.diag([1.0, 1.0, 1.5, 1.0])
    c, s = np.cos(0.4), np.sin(0.4)
    oblique = np.eye(4)
    oblique[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag([1.2, 1.2, 2.5])
    peak_volume = {}
    for preset in ("large", "twist", "tilt", "contraction", "voiding"):
        motion = phantom.organ_motion(organ, affine, preset, 3, 4)
        frames, out_affine = phantom.moving_frames(organ, affine, motion, grid_affine=oblique)
        assert np.allclose(out_affine[:3, :3], oblique[:3, :3])
        v0, _ = solid_surface(frames[..., 0] > 0, out_affine)
        surface = TriangleSurface(*solid_surface(frames[..., 2] > 0, out_affine))
        mapped = motion.forward(v0, 2)
        # two binary marching-cubes surfaces of 1.2 x 1.2 x 2.5 mm voxels: each is within about
        # an eighth of the mean voxel (1.63 mm) of the smooth truth on average
        assert surface.distance(mapped).mean() <= 0.25 * 1.63, preset
        assert surface.distance(mapped).max() <= 2.5, preset  # one thick slice
        assert np.linalg.norm(mapped - v0, axis=1).max() > 3.0, preset  # not the identity
        inverse = motion.inverse(mapped, 2)
        assert np.abs(inverse - v0).max() < 1e-5
        if preset == "tilt":  # a rigid turn of 12 degrees times the scaling at the peak
            turn, _ = polar(motion.linear[2])
            assert np.degrees(np.arccos((np.trace(turn) - 1) / 2)) == pytest.approx(12.0)
        volumes = frames.reshape(-1, 3).sum(0)
        peak_volume[preset] = volumes[2] / volumes[0]
    assert peak_volume["contraction"] < 0.55  # -50 % at the peak
    assert 0.09 < peak_volume["voiding"] < 0.16  # an eighth left


def test_a_random_motion_is_its_seeds_own_and_within_its_ranges(tmp_path):
    """`--motion random`: the same seed draws the same motion, another seed another; every
    draw is at rest at frame 0 and at the period's end, invertible, and within the ranges
    of MOTIONS["random"]; the command line draws it from --seed and the frames follow it."""
    import nibabel as nib
    from click.testing import CliRunner

    from bladder4d.cli import main

    organ = _ellipsoid_organ()
    affine = np.diag([1.0, 1.0, 1.5, 1.0])
    points = apply_affine(affine, np.argwhere(organ).astype(float))
    draw = {seed: phantom.organ_motion(organ, affine, "random", 5, 4, seed=seed)
            for seed in range(12)}
    again = phantom.organ_motion(organ, affine, "random", 5, 4, seed=3).to_arrays()
    assert all(np.array_equal(v, draw[3].to_arrays()[k]) for k, v in again.items())
    most = phantom.MOTIONS["random"]
    half = phantom.principal_axes(points)[2][0]  # the twist's length: the half-length, mm
    turns, pushes = [], []
    for motion in draw.values():
        assert np.abs(motion.forward(points, 0) - points).max() < 1e-12
        assert np.abs(motion.forward(points, 4) - points).max() < 1e-9  # back at rest
        peak = motion.forward(points, 2)
        assert np.abs(motion.inverse(peak, 2) - points).max() < 1e-5
        assert np.linalg.norm(motion.drift[2]) <= most["drift"] + 1e-9
        assert most["push"] / 3 - 1e-9 <= motion.amplitude[2] <= most["push"] + 1e-9
        turn, stretch = polar(motion.linear[2])
        assert np.all(np.abs(np.linalg.eigvalsh(stretch) - 1) <= most["scaling"][0] + 1e-9)
        turns.append(np.degrees(np.arccos(np.clip((np.trace(turn) - 1) / 2, -1, 1))))
        assert np.degrees(abs(motion.twist[2]) * half) <= most["twist"] + 1e-6
        pushes.append(motion.push_direction)
    assert max(turns) <= most["tilt"] + 1e-6 and np.ptp(turns) > 3
    assert np.ptp(np.array(pushes), axis=0).max() > 1  # the far end differs between seeds
    # the command line: --seed draws it, and frame 2 is the organ moved by it
    nib.save(nib.Nifti1Image(organ.astype(np.uint8), affine), str(tmp_path / "organ.nii.gz"))
    for seed in (5, 6):
        result = CliRunner().invoke(main, [
            "phantom", str(tmp_path / f"r{seed}.nii.gz"), "--from", str(tmp_path / "organ.nii.gz"),
            "--motion", "random", "--seed", str(seed), "--frames", "3", "--period", "4", "-q"])
        assert result.exit_code == 0, result.output
    truth = {seed: read_stage(tmp_path / f"r{seed}_truth.h5", "phantom_truth")
             for seed in (5, 6)}
    assert np.allclose(truth[5]["motion/linear"],
                       phantom.organ_motion(organ, affine, "random", 3, 4, seed=5).linear)
    assert not np.allclose(truth[5]["motion/drift"], truth[6]["motion/drift"])
    seq = open_sequence(tmp_path / "r5.nii.gz")
    motion = phantom.Motion.from_arrays(truth[5].data)
    v0, _ = mask_surface(seq.frame(0), seq.affine)
    surface = TriangleSurface(*mask_surface(seq.frame(2), seq.affine))
    # two binary marching-cubes surfaces, each within about an eighth of the mean voxel
    # (1.17 mm) of the smooth truth on average
    assert surface.distance(motion.forward(v0, 2)).mean() <= 0.25 * 1.17


def test_frames_read_the_exact_inverse_wherever_they_depend_on_it(monkeypatch):
    """The frames' voxels are placed by a coarse inverse of the motion first and to 1e-7 mm
    only in the smoothed surface's band: the same frames, voxel for voxel, as from the exact
    inverse at every voxel, under a push with jitter and with boundary flips, on thick
    oblique slices."""
    organ = _ellipsoid_organ()
    affine = np.diag([1.0, 1.0, 1.5, 1.0])
    oblique = np.eye(4)
    oblique[:3, :3] = np.array([[0.92, -0.39, 0], [0.39, 0.92, 0], [0, 0, 1]]) @ np.diag(
        [1.2, 1.2, 2.5])
    motion = phantom.organ_motion(organ, affine, "large", 3, 4)
    noise = {"jitter_mm": 0.5, "flips": 0.1, "seed": 3}
    quick = phantom.moving_frames(organ, affine, motion, grid_affine=oblique, **noise)
    monkeypatch.setattr(phantom, "COARSE_INVERSE_MM", 1e-7)
    exact = phantom.moving_frames(organ, affine, motion, grid_affine=oblique, **noise)
    assert np.allclose(quick[1], exact[1]) and np.array_equal(quick[0], exact[0])
    # the check can fail: a coarser inverse not refined anywhere changes voxels
    monkeypatch.setattr(phantom, "COARSE_INVERSE_MM", 10.0)
    monkeypatch.setattr(phantom, "_BAND", 0.5)
    assert not np.array_equal(phantom.moving_frames(organ, affine, motion,
                                                    grid_affine=oblique, **noise)[0], exact[0])


def test_drift_is_rigid_push_is_local_and_stretch_is_affine():
    """The `drift` preset moves every point by the same translation (the large motion's, 7.1
    mm at the peak), the `push` preset moves only the organ's far end (breathing's push),
    the `stretch` preset is breathing's stretch alone (affine)."""
    organ = _ellipsoid_organ()
    affine = np.diag([1.0, 1.0, 1.5, 1.0])
    points = apply_affine(affine, np.argwhere(organ)[::7].astype(float))
    drift = phantom.organ_motion(organ, affine, "drift", 5, 8)
    moved = drift.forward(points, 4) - points
    assert np.abs(moved - np.array([4.0, -3.0, 5.0])).max() < 1e-9
    half = drift.forward(points, 2) - points  # half way through the cycle: half the drift
    assert np.abs(half - np.array([2.0, -1.5, 2.5])).max() < 1e-9
    push = phantom.organ_motion(organ, affine, "push", 5, 8)
    shift = np.linalg.norm(push.forward(points, 4) - points, axis=1)
    assert shift.max() == pytest.approx(5.0, abs=0.5)  # at the far end
    across = np.linalg.norm(points - push.push_centre, axis=1) > 20.0
    assert shift[across].max() < 0.5  # far from the push, nothing moves
    # `stretch`: breathing's stretch alone, an affine map about the organ's centre
    stretch = phantom.organ_motion(organ, affine, "stretch", 5, 8)
    breathing = phantom.organ_motion(organ, affine, "breathing", 5, 8)
    np.testing.assert_allclose(stretch.linear, breathing.linear)
    assert not stretch.amplitude.any() and breathing.amplitude.max() == pytest.approx(5.0)
    moved = stretch.forward(points, 4)
    linear = (points - stretch.centre) @ stretch.linear[4].T + stretch.centre
    np.testing.assert_allclose(moved, linear, atol=1e-9)


def _ball_on_slices() -> tuple[np.ndarray, np.ndarray]:
    """A ball of radius 10 mm centred at the origin, as a mask of 1 x 1 x 3 mm voxels
    (40 x 40 x 14) and its (4, 4) affine."""
    h = np.array([1.0, 1.0, 3.0])
    n = np.array([40, 40, 14])
    centres = (np.indices(n).reshape(3, -1).T + 0.5) * h - n * h / 2
    affine = np.diag([*h, 1.0])
    affine[:3, 3] = h / 2 - n * h / 2
    return ((centres**2).sum(1) <= 10.0**2).reshape(n), affine


def test_a_mask_on_thick_slices_moves_across_them_in_its_frames():
    """`phantom --from` of a ball on its own 1 x 1 x 3 mm grid, drifting 5 mm along the
    slices' normal in 9 frames: with the source's surface interpolated between its slices,
    the frames' centroids follow the drift across the slices within 0.35 mm on average
    (without: the ball's staircase of whole slices moves in the frames only where a terrace
    passes a slice centre); frame 0 is the mask itself."""
    organ, affine = _ball_on_slices()
    known = phantom.organ_motion(organ, affine, "drift", 9, 16)
    miss = {}
    for ratio in (2.0, 0.0):
        frames, out_affine = phantom.moving_frames(organ, affine, known, resample_ratio=ratio)
        seen = np.array([apply_affine(out_affine, np.argwhere(frames[..., t]).astype(float))
                         .mean(0) for t in range(9)])
        miss[ratio] = np.abs((seen - seen[0])[:, 2] - known.drift[:, 2]).mean()
        if ratio:
            assert abs(int(frames[..., 0].sum()) - int(organ.sum())) <= 0.01 * organ.sum()
    assert miss[2.0] < 0.35
    assert miss[2.0] < miss[0.0] - 0.1


def test_phantom_from_a_users_mask_on_the_command_line(tmp_path):
    import nibabel as nib
    from click.testing import CliRunner

    from bladder4d.cli import main
    from tests.conftest import ball

    nib.save(nib.Nifti1Image(ball(32, 10.0).astype(np.uint8), np.diag([-1.0, 1.0, 2.0, 1.0])),
             str(tmp_path / "organ.nii.gz"))
    result = CliRunner().invoke(main, ["phantom", str(tmp_path / "seq.nii.gz"), "--from",
                                       str(tmp_path / "organ.nii.gz"), "--motion", "large",
                                       "--frames", "3", "--period", "4", "-q"])
    assert result.exit_code == 0, result.output
    seq = open_sequence(tmp_path / "seq.nii.gz")
    assert seq.n_frames == 3 and np.allclose(seq.spacing, [1.0, 1.0, 2.0])
    truth = read_stage(tmp_path / "seq_truth.h5", "phantom_truth")
    assert np.abs(truth["motion/drift"][2]).max() > 3.0
    # segmentation noise on the user's mask: smooth jitter and flips, the truth unchanged
    noisy = CliRunner().invoke(main, ["phantom", str(tmp_path / "noisy.nii.gz"), "--from",
                                      str(tmp_path / "organ.nii.gz"), "--motion", "large",
                                      "--frames", "3", "--period", "4", "--jitter", "0.5",
                                      "--noise", "0.1", "--seed", "2", "-q"])
    assert noisy.exit_code == 0, noisy.output
    noisy_truth = read_stage(tmp_path / "noisy_truth.h5", "phantom_truth")
    assert np.array_equal(noisy_truth["motion/drift"], truth["motion/drift"])
    rough = open_sequence(tmp_path / "noisy.nii.gz")
    clean_surface = TriangleSurface(*mask_surface(seq.frame(2), seq.affine))
    offset = clean_surface.distance(mask_surface(rough.frame(2), rough.affine)[0]).mean()
    assert 0.2 < offset < 1.0  # moved, by about the jitter's rms and the flips
    bad = CliRunner().invoke(main, ["phantom", str(tmp_path / "x.nii.gz"), "--from",
                                    str(tmp_path / "missing.nii.gz")])
    assert bad.exit_code == 1 and "file not found" in bad.output
    assert not (tmp_path / "x.nii.gz").exists()
    # another frame of a sequence: the organ moved is that frame's (at rest in frame 0)
    chosen = CliRunner().invoke(main, ["phantom", str(tmp_path / "from2.nii.gz"), "--from",
                                       str(tmp_path / "seq.nii.gz"), "--source-frame", "2",
                                       "--motion", "still", "--frames", "2", "-q"])
    assert chosen.exit_code == 0, chosen.output
    moved = open_sequence(tmp_path / "from2.nii.gz")  # cropped to the organ's reach

    def voxels_mm(sequence, t):
        return sequence.world(np.argwhere(sequence.frame(t)).astype(float))

    assert moved.frame(0).sum() == seq.frame(2).sum()
    assert np.allclose(voxels_mm(moved, 0).mean(0), voxels_mm(seq, 2).mean(0))
    assert not np.allclose(voxels_mm(seq, 0).mean(0), voxels_mm(seq, 2).mean(0), atol=1.0)
    beyond = CliRunner().invoke(main, ["phantom", str(tmp_path / "y.nii.gz"), "--from",
                                       str(tmp_path / "seq.nii.gz"), "--source-frame", "3"])
    assert beyond.exit_code == 1 and "frame 3: the sequence has 3" in beyond.output


def test_an_organ_too_small_for_its_motion_is_refused_not_lost_from_its_frames(tmp_path):
    """A speck a few voxels across is smoothed and pushed out of its frames (the push is mm,
    at least 8 mm wide): `phantom --from` refuses it in one line and writes nothing, where
    the frames of an organ keep the volume the motion gives them."""
    import nibabel as nib
    from click.testing import CliRunner

    from bladder4d.cli import main
    from bladder4d.pipeline.phantom import KEPT_VOLUME, check_organ_kept
    from tests.conftest import ball

    speck = np.zeros((24, 24, 24), dtype=np.uint8)
    speck[11, 11:13, 5:19] = 1  # a plate one voxel thick: smoothed away in every frame
    nib.save(nib.Nifti1Image(speck, np.diag([1.0, 1.0, 1.5, 1.0])), str(tmp_path / "s.nii.gz"))
    result = CliRunner().invoke(main, ["phantom", str(tmp_path / "seq.nii.gz"), "--from",
                                       str(tmp_path / "s.nii.gz"), "--frames", "5", "--period",
                                       "8"])
    assert result.exit_code == 1, result.output
    assert "too small for this motion" in result.output
    assert len([line for line in result.output.splitlines() if "error" in line]) == 1
    assert not (tmp_path / "seq.nii.gz").exists() and not (tmp_path / "seq_truth.h5").exists()
    # an organ of 10 voxels' radius keeps its volume under the motion that empties a bladder
    organ = ball(40, 10.0)
    voiding = phantom.organ_motion(organ, np.eye(4), "voiding", 5, 8)
    frames, _ = phantom.moving_frames(organ, np.eye(4), voiding)
    check_organ_kept(frames, voiding, int(organ.sum()), "organ")
    kept = frames[..., 4].sum() / frames[..., 0].sum()
    assert KEPT_VOLUME * 0.12 < kept < 0.2  # an eighth of the volume at the peak, as said


def test_segmentation_jitter_moves_the_boundary_by_its_rms_and_nothing_else():
    """`phantom --jitter`: each frame's boundary moved along its normal by a smooth random
    offset of the given rms (measured radially on a ball at 0.6 mm voxels, where the binary
    surface alone is within ~0.1 mm), different in every frame, the same for the same seed,
    and no speck away from the organ."""
    from bladder4d.mesh import mask_surface

    h, radius = 0.6, 20.0
    n = int(2 * (radius + 6) / h)
    centred = (np.indices((n, n, n)) + 0.5) * h - n * h / 2
    ball = (centred**2).sum(0) <= radius**2
    affine = np.diag([h, h, h, 1.0])
    affine[:3, 3] = h / 2 - n * h / 2
    still = phantom.organ_motion(ball, affine, "still", 3, 4)
    plain, plain_affine = phantom.moving_frames(ball, affine, still)
    rms = {}
    for jitter in (0.0, 0.6):
        frames, out_affine = phantom.moving_frames(ball, affine, still, jitter_mm=jitter, seed=3)
        again, _ = phantom.moving_frames(ball, affine, still, jitter_mm=jitter, seed=3)
        assert np.array_equal(frames, again)
        offsets = []
        for t in range(3):
            mask = frames[..., t] > 0
            assert ndimage.label(mask)[1] == 1  # one component: no speck lifted far away
            vertices, _ = mask_surface(mask, out_affine)
            offsets.append(np.linalg.norm(vertices, axis=1) - radius)  # centred at 0
        rms[jitter] = float(np.sqrt(np.mean(np.concatenate(offsets) ** 2)))
        if jitter == 0:
            assert np.array_equal(frames, plain) and np.allclose(out_affine, plain_affine)
        else:
            assert not np.array_equal(frames[..., 0], frames[..., 1])
    assert rms[0.0] < 0.15
    assert 0.48 < np.sqrt(rms[0.6] ** 2 - rms[0.0] ** 2) < 0.72


def test_the_built_in_phantom_takes_the_same_jitter():
    from bladder4d.mesh import mask_surface

    p = {**quick_config()["phantom"], "frames": 1}
    clean, affine, _ = phantom.make_frames(p)
    jittered, _, _ = phantom.make_frames({**p, "jitter": 0.5, "seed": 1})
    surface = TriangleSurface(*mask_surface(clean[..., 0] > 0, affine))
    moved = surface.distance(mask_surface(jittered[..., 0] > 0, affine)[0])
    assert 0.35 < np.sqrt(np.mean(moved**2)) < 0.65  # the rms offset, on 1 mm voxels


def test_a_phantom_converted_to_another_format_keeps_its_truth(tmp_path):
    """`score` and `run --truth` take the phantom's truth for the same masks saved another
    way (uncompressed, as floats) and refuse it for a sequence whose masks differ by one
    voxel."""
    import nibabel as nib

    from bladder4d import pipeline
    from bladder4d.errors import BadInput
    from bladder4d.io.stagefile import sha256
    from bladder4d.pipeline.score import read_truth

    cfg = quick_config()
    cfg["phantom"].update(frames=3, noise=0.05)
    pipeline.make_phantom(tmp_path / "seq.nii.gz", tmp_path / "truth.h5", cfg)
    img = nib.load(tmp_path / "seq.nii.gz")
    data = np.asarray(img.dataobj).astype(np.float32)
    nib.save(nib.Nifti1Image(data, img.affine), tmp_path / "plain.nii")
    changed = data.copy()
    changed[(*np.argwhere(data[..., 1] == 0)[0], 1)] = 1.0
    nib.save(nib.Nifti1Image(changed, img.affine), tmp_path / "changed.nii.gz")
    for name in ("seq.nii.gz", "plain.nii"):
        path = tmp_path / name
        assert read_truth(tmp_path / "truth.h5", path, sha256(path), name).data
    path = tmp_path / "changed.nii.gz"
    with pytest.raises(BadInput, match="another sequence"):
        read_truth(tmp_path / "truth.h5", path, sha256(path), "changed")


def test_the_frames_can_lie_on_the_masks_voxels_moved_by_part_of_a_voxel(tmp_path):
    """`phantom --from --grid-offset 0.5`: the frames' lattice is the mask's own moved by half
    a voxel along every axis, the truth still carries frame 0's surface onto each frame's
    within a voxel, frame 0 is no longer the mask itself, and the truth file carries the
    moved lattice."""
    import nibabel as nib
    from click.testing import CliRunner

    from bladder4d.cli import main
    from bladder4d.mesh.surface import finer_grid, solid_surface

    organ, affine = _ball_on_slices()
    h = np.array([1.0, 1.0, 3.0])
    known = phantom.organ_motion(organ, affine, "large", 3, 4)
    frames = {offset: phantom.moving_frames(organ, affine, known, grid_offset=offset)
              for offset in (0.0, 0.5)}
    ijk = np.linalg.solve(frames[0.0][1], frames[0.5][1][:, 3])[:3]
    assert np.allclose(ijk % 1, 0.5)  # the lattice moved by half a voxel, crop aside
    assert np.allclose(frames[0.5][1][:3, :3], affine[:3, :3])
    seq, out_affine = frames[0.5]
    # the surfaces as tracking sees them: interpolated between the slices
    v0, _ = solid_surface(*finer_grid(seq[..., 0] > 0, out_affine), 0.5)
    mapped = known.forward(v0, 2)
    surface = TriangleSurface(*solid_surface(*finer_grid(seq[..., 2] > 0, out_affine), 0.5))
    assert surface.distance(mapped).mean() <= 0.25 * h.mean()
    assert surface.distance(mapped).max() <= h.max()  # one thick slice
    assert np.linalg.norm(mapped - v0, axis=1).max() > 3.0  # not the identity
    assert int(frames[0.0][0][..., 0].sum()) == int(organ.sum())  # the mask's own voxels
    assert int(seq[..., 0].sum()) != int(organ.sum())

    nib.save(nib.Nifti1Image(organ.astype(np.uint8), affine), str(tmp_path / "organ.nii.gz"))
    result = CliRunner().invoke(main, ["phantom", str(tmp_path / "seq.nii.gz"), "--from",
                                       str(tmp_path / "organ.nii.gz"), "--motion", "large",
                                       "--frames", "3", "--period", "4", "--grid-offset", "0.5"])
    assert result.exit_code == 0, result.output
    assert "--grid-offset" not in result.output and "grid_offset: 0.5" in result.output
    truth = read_stage(tmp_path / "seq_truth.h5", "phantom_truth")
    assert np.allclose(truth["affine"], out_affine)
    # on these 3 mm slices, without an offset: said to flatter the tracking, in one line
    plain = CliRunner().invoke(main, ["phantom", str(tmp_path / "plain.nii.gz"), "--from",
                                      str(tmp_path / "organ.nii.gz"), "--frames", "2"])
    assert plain.exit_code == 0, plain.output
    said = [line for line in plain.output.splitlines() if "--grid-offset" in line]
    assert len(said) == 1 and "frame 0 gives the mask back" in said[0]
    assert np.array_equal(open_sequence(tmp_path / "seq.nii.gz").frame(2), seq[..., 2] > 0)
    refused = CliRunner().invoke(main, ["phantom", str(tmp_path / "x.nii.gz"), "--from",
                                        str(tmp_path / "organ.nii.gz"), "--grid-offset", "1"])
    assert refused.exit_code == 2 and "--grid-offset" in refused.output
    built_in = CliRunner().invoke(main, ["phantom", str(tmp_path / "x.nii.gz"),
                                         "--grid-offset", "0.5"])
    assert built_in.exit_code == 1 and "--from" in built_in.output
    assert len(built_in.output.strip().splitlines()) == 1
    assert not (tmp_path / "x.nii.gz").exists()


def test_a_motion_preset_moves_the_built_in_organ_when_no_mask_is_given(tmp_path):
    """`phantom OUT --motion drift` without --from: the built-in organ at rest, moved by the
    preset on its own grid (not the built-in phantom's own motion, silently)."""
    from click.testing import CliRunner

    from bladder4d.cli import main

    runner = CliRunner()
    own = runner.invoke(main, ["phantom", str(tmp_path / "own.nii.gz"), "--frames", "5",
                               "--period", "8", "-q"])
    moved = runner.invoke(main, ["phantom", str(tmp_path / "drift.nii.gz"), "--motion", "drift",
                                 "--frames", "5", "--period", "8", "-q"])
    assert own.exit_code == 0 and moved.exit_code == 0, own.output + moved.output
    from bladder4d import config

    rest, _ = phantom.rest_mask(config.load()["phantom"])
    built = open_sequence(tmp_path / "own.nii.gz")
    drifted = open_sequence(tmp_path / "drift.nii.gz")
    assert np.array_equal(built.frame(0), rest)  # the same organ at rest

    def centroid_mm(sequence, t):
        return sequence.world(np.argwhere(sequence.frame(t)).astype(float)).mean(0)

    assert drifted.frame(0).sum() == rest.sum()  # frame 0: the organ's own voxels
    assert np.allclose(centroid_mm(drifted, 0), centroid_mm(built, 0), atol=1e-6)
    peak = np.array(phantom.MOTIONS["drift"]["drift"])  # a rigid drift, the whole of it at 4
    assert np.allclose(centroid_mm(drifted, 4) - centroid_mm(drifted, 0), peak, atol=0.1)
    own_motion = centroid_mm(built, 4) - centroid_mm(built, 0)  # its breathing, no 7 mm drift
    assert np.linalg.norm(own_motion - peak) > 5.0
    truth = read_stage(tmp_path / "drift_truth.h5", "phantom_truth")
    assert truth.attrs["motion"] == "drift" and np.abs(truth["motion/drift"]).max() > 4.0
    assert read_stage(tmp_path / "own_truth.h5", "phantom_truth").attrs["motion"] == "phantom"


def test_bumps_are_local_pushes_on_the_surface_in_random_directions(tmp_path):
    """`--motion bumps`: K pushes of the seed's own, centred on the organ's boundary, each
    along its own direction; no scaling, turn or drift of the whole; at rest at frame 0 and
    at the period's end, invertible, the slope bound kept; the truth file carries the K
    pushes, and the frames follow them."""
    import nibabel as nib
    from click.testing import CliRunner

    from bladder4d.cli import main

    organ = _ellipsoid_organ()
    affine = np.diag([1.0, 1.0, 1.5, 1.0])
    points = apply_affine(affine, np.argwhere(organ).astype(float))
    shell = apply_affine(affine, np.argwhere(organ & ~ndimage.binary_erosion(organ)).astype(float))
    most = phantom.MOTIONS["bumps"]
    k = most["pushes"]
    draws = [phantom.organ_motion(organ, affine, "bumps", 5, 4, seed=seed) for seed in range(6)]
    for motion in draws:
        assert motion.amplitude.shape == (5, k) and motion.push_centre.shape == (k, 3)
        assert np.allclose(np.linalg.norm(motion.push_direction, axis=1), 1.0)
        # each centre a boundary voxel of the organ; each push within its range
        assert np.abs(shell[:, None] - motion.push_centre).sum(-1).min(0).max() < 1e-9
        assert np.all(motion.amplitude[2] <= most["push"][1] + 1e-9)
        slope = (motion.amplitude[2] / motion.push_width).sum() * np.exp(-0.5)
        assert slope <= phantom.BUMPS_MAX_SLOPE + 1e-9
        assert np.allclose(motion.linear, np.eye(3)) and not np.any(motion.drift)
        assert np.abs(motion.forward(points, 4) - points).max() < 1e-9  # back at rest
        peak = motion.forward(points, 2)
        assert np.abs(motion.inverse(peak, 2) - points).max() < 1e-5
        moved = np.linalg.norm(peak - points, axis=1)
        # local: each push's own place moves by its amplitude, less what the others' tails
        # can take off there; points far from all of them barely move
        a, w = motion.amplitude[2], motion.push_width
        centres = motion.push_centre
        gap = np.linalg.norm(centres[:, None] - centres, axis=-1)
        tails = (a * np.exp(-gap**2 / (2 * w**2))).sum(1) - a  # the others' at each centre
        there = np.linalg.norm(motion.forward(centres, 2) - centres, axis=1)
        assert np.all(there >= a - tails - 1e-9)
        far = np.linalg.norm(points[:, None] - centres, axis=-1).min(1) > 2 * w.max()
        assert far.any() and moved[far].max() <= a.sum() * np.exp(-2) + 1e-9
    # another seed, other places
    assert not np.allclose(draws[0].push_centre, draws[1].push_centre)
    # the command line and the truth file: K pushes written and read back
    nib.save(nib.Nifti1Image(organ.astype(np.uint8), affine), str(tmp_path / "organ.nii.gz"))
    result = CliRunner().invoke(main, [
        "phantom", str(tmp_path / "b.nii.gz"), "--from", str(tmp_path / "organ.nii.gz"),
        "--motion", "bumps", "--seed", "4", "--frames", "3", "--period", "4", "-q"])
    assert result.exit_code == 0, result.output
    truth = read_stage(tmp_path / "b_truth.h5", "phantom_truth")
    motion = phantom.Motion.from_arrays(truth.data)
    expected = phantom.organ_motion(organ, affine, "bumps", 3, 4, seed=4)
    assert np.allclose(motion.push_width, expected.push_width)
    assert truth.attrs["motion"] == "bumps"
    seq = open_sequence(tmp_path / "b.nii.gz")
    v0, _ = mask_surface(seq.frame(0), seq.affine)
    surface = TriangleSurface(*mask_surface(seq.frame(2), seq.affine))
    assert np.linalg.norm(motion.forward(v0, 2) - v0, axis=1).max() > 1.0  # it moves
    assert surface.distance(motion.forward(v0, 2)).mean() <= 0.25 * 1.17  # as for random
