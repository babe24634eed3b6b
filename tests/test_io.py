import time

import h5py
import nibabel as nib
import numpy as np
import pytest

from bladder4d.errors import BadInput
from bladder4d.io import apply_affine, atomic_path, open_sequence, read_stage, write_stage


def test_flipped_anisotropic_oblique_affines_give_world_points(tmp_path):
    theta = 0.3
    rot = np.array([[np.cos(theta), -np.sin(theta), 0], [np.sin(theta), np.cos(theta), 0],
                    [0, 0, 1]])
    affine = np.eye(4)
    affine[:3, :3] = rot @ np.diag([-1.0, 0.8, 2.5])  # flipped x, anisotropic, oblique
    affine[:3, 3] = [10.0, -20.0, 5.0]
    data = np.zeros((6, 7, 8), np.uint8)
    data[2, 3, 4] = 1
    nib.save(nib.Nifti1Image(data, affine), str(tmp_path / "a.nii.gz"))
    seq = open_sequence(tmp_path / "a.nii.gz")
    ijk = np.argwhere(seq.frame(0))[0]
    expected = rot @ (np.array([-2.0, 3 * 0.8, 4 * 2.5])) + [10.0, -20.0, 5.0]
    assert np.allclose(seq.world(ijk), expected)
    assert np.allclose(seq.spacing, [1.0, 0.8, 2.5])
    assert np.allclose(seq.to_voxel(seq.world(ijk)), ijk)
    assert np.allclose(apply_affine(affine, [[0, 0, 0]]), [[10.0, -20.0, 5.0]])


def test_folder_of_frames_in_natural_order_and_frame_interval(tmp_path):
    for t in (10, 2, 1):
        data = np.zeros((8, 8, 8), np.uint8)
        data[1 : 1 + t % 6, 2:5, 2:5] = 1
        nib.save(nib.Nifti1Image(data, np.eye(4)), str(tmp_path / f"frame{t}.nii.gz"))
    seq = open_sequence(tmp_path)
    assert [p.name for p in seq.sources] == ["frame1.nii.gz", "frame2.nii.gz", "frame10.nii.gz"]
    assert seq.frame(2).sum() == 4 * 9
    img = nib.Nifti1Image(np.ones((4, 4, 4, 3), np.uint8), np.eye(4))
    img.header.set_xyzt_units("mm", "msec")
    img.header["pixdim"][4] = 250
    nib.save(img, str(tmp_path / "timed.nii"))
    assert open_sequence(tmp_path / "timed.nii").frame_interval == pytest.approx(0.25)


def test_stage_files_round_trip_with_provenance_and_refuse_wrong_stage(tmp_path):
    src = tmp_path / "input.txt"
    src.write_text("x")
    path = write_stage(tmp_path / "m.h5", "mesh", {"vertices": np.ones((3, 3)),
                                                   "faces": np.zeros((1, 4), np.int64),
                                                   "covariance/planarity": np.arange(3.0)},
                       config={"mesh": {"vertices": 3}}, sources=[src])
    stage = read_stage(path, "mesh")
    assert np.array_equal(stage["covariance/planarity"], np.arange(3.0))
    for key in ("bladder4d_version", "stage", "command", "config", "source", "source_sha256",
                "created", "format_version"):
        assert key in stage.attrs
    assert stage.config == {"mesh": {"vertices": 3}}
    with pytest.raises(BadInput, match="expected a 'track' file"):
        read_stage(path, "track")
    with h5py.File(tmp_path / "foreign.h5", "w") as fh:
        fh["x"] = 1
    with pytest.raises(BadInput, match="not a bladder4d stage file"):
        read_stage(tmp_path / "foreign.h5", "mesh")
    (tmp_path / "junk.h5").write_text("junk")
    with pytest.raises(BadInput, match="HDF5"):
        read_stage(tmp_path / "junk.h5", "mesh")


def test_interrupted_atomic_write_keeps_the_previous_file(tmp_path):
    target = tmp_path / "out.h5"
    write_stage(target, "mesh", {"vertices": np.zeros((2, 3))})
    before = target.read_bytes()
    with pytest.raises(KeyboardInterrupt):
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"half a file")
            raise KeyboardInterrupt
    assert target.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.h5"]


def test_a_sheared_affine_is_refused_in_every_input_path(tmp_path):
    from click.testing import CliRunner

    from bladder4d.cli import main

    sheared = np.eye(4)
    sheared[0, 1] = 0.3  # the y voxel axis leans towards x
    data = np.zeros((8, 8, 8), np.uint8)
    data[2:6, 2:6, 2:6] = 1
    nib.save(nib.Nifti1Image(data, sheared), str(tmp_path / "one.nii.gz"))
    (tmp_path / "frames").mkdir()
    for t in range(2):
        nib.save(nib.Nifti1Image(data, sheared), str(tmp_path / "frames" / f"f{t}.nii.gz"))
    for source in (tmp_path / "one.nii.gz", tmp_path / "frames"):
        with pytest.raises(BadInput, match="sheared"):
            open_sequence(source)
        result = CliRunner().invoke(main, ["mesh", str(source), "-o", str(tmp_path / "m.h5")])
        assert result.exit_code == 1 and "sheared" in result.output
        assert len(result.output.strip().splitlines()) == 1
    assert not (tmp_path / "m.h5").exists()


def test_frames_of_a_compressed_4d_file_read_in_any_order(tmp_path):
    """The 4D file stays open between frames (read on, not from the start, for every frame):
    frames read forward, backward and again equal the stored ones."""
    rng = np.random.default_rng(1)
    data = (rng.random((9, 8, 7, 6)) > 0.5).astype(np.uint8)
    path = tmp_path / "seq.nii.gz"
    nib.save(nib.Nifti1Image(data, np.eye(4)), str(path))
    seq = open_sequence(path)
    for t in (0, 1, 5, 2, 5, 0, 3):
        assert np.array_equal(seq.raw_frame(t), data[..., t])


def test_a_label_map_is_recognised_by_every_voxel(tmp_path):
    """A third label in a few voxels makes a label map, even where a 1-in-8 sample of the
    grid misses them; a binary or probability mask does not."""
    big = np.zeros((140, 140, 140), dtype=np.uint8)  # above the size once sampled
    big[20:100, 20:100, 20:100] = 1
    big[51, 51, 51] = 7  # one voxel at odd indices
    nib.save(nib.Nifti1Image(big, np.eye(4)), str(tmp_path / "labels.nii.gz"))
    with pytest.raises(BadInput, match=r"looks like a label map \(values 0, 1, 7\)"):
        open_sequence(tmp_path / "labels.nii.gz").frame(0)
    assert open_sequence(tmp_path / "labels.nii.gz", label=7).frame(0).sum() == 1
    big[51, 51, 51] = 1
    nib.save(nib.Nifti1Image(big, np.eye(4)), str(tmp_path / "binary.nii.gz"))
    assert open_sequence(tmp_path / "binary.nii.gz").frame(0).sum() == 80**3
    soft = np.where(big > 0, 0.9, 0.0).astype(np.float32)
    soft[20, 20:100, 20:100] = 0.3  # a probability map: thresholded, not a label map
    nib.save(nib.Nifti1Image(soft, np.eye(4)), str(tmp_path / "soft.nii.gz"))
    assert open_sequence(tmp_path / "soft.nii.gz").frame(0).sum() == 79 * 80**2
    # a distance map (or an image) is none of these, and is said to be so
    distance = (np.sqrt(((np.indices((30, 30, 30)) - 15.0) ** 2).sum(0)) - 8.0)
    nib.save(nib.Nifti1Image(distance.astype(np.float32), np.eye(4)), str(tmp_path / "d.nii.gz"))
    with pytest.raises(BadInput, match=r"continuous values from -8 to 17\.98.*distance map"):
        open_sequence(tmp_path / "d.nii.gz").frame(0)
    # an MRI image given by mistake: its intensities are no label map
    image = np.random.default_rng(0).integers(0, 4000, size=(30, 30, 30)).astype(np.uint16)
    nib.save(nib.Nifti1Image(image, np.eye(4)), str(tmp_path / "image.nii.gz"))
    with pytest.raises(BadInput, match=r"distinct values from 0 to 399\d \(an image"):
        open_sequence(tmp_path / "image.nii.gz").frame(0)
    # a mask resampled with a spline rings a little beyond [0, 1]: still a mask
    ringing = np.where(big > 0, 1.0, 0.0).astype(np.float32)
    ringing[19, 20:100, 20:100], ringing[20, 20:100, 20:100] = -0.08, 1.07
    nib.save(nib.Nifti1Image(ringing, np.eye(4)), str(tmp_path / "ringing.nii.gz"))
    assert open_sequence(tmp_path / "ringing.nii.gz").frame(0).sum() == 80**3
    labels = np.where(big > 0, 2.0, 0.0).astype(np.float32)
    labels[51, 51, 51] = 5.0  # a label map stored as floats is still a label map
    nib.save(nib.Nifti1Image(labels, np.eye(4)), str(tmp_path / "float_labels.nii.gz"))
    with pytest.raises(BadInput, match=r"looks like a label map \(values 0\.0, 2\.0, 5\.0\)"):
        open_sequence(tmp_path / "float_labels.nii.gz").frame(0)


def test_a_series_with_axes_of_length_one_and_a_two_valued_mask_read_as_masks(tmp_path):
    """(X, Y, Z, 1, T) and (X, Y, Z, T, 1), as some tools write a series, are the 4D series;
    two axes of frames are refused. A mask stored with two values is the higher one, also
    when the lower is not 0 (0.05 / 0.95, 1 / 2)."""
    rng = np.random.default_rng(2)
    data = (rng.random((9, 8, 7, 5)) > 0.5).astype(np.uint8)
    for name, stored in (("a", data[:, :, :, None, :]), ("b", data[..., None])):
        nib.save(nib.Nifti1Image(stored, np.eye(4)), str(tmp_path / f"{name}.nii.gz"))
        seq = open_sequence(tmp_path / f"{name}.nii.gz")
        assert seq.n_frames == 5 and seq.shape == (9, 8, 7)
        for t in (0, 3, 4, 1):
            assert np.array_equal(seq.frame(t), data[..., t] > 0)
    nib.save(nib.Nifti1Image(np.ones((9, 8, 7, 2, 5), np.uint8), np.eye(4)),
             str(tmp_path / "two.nii.gz"))
    with pytest.raises(BadInput, match="expected a 3D or 4D image, got 5-D"):
        open_sequence(tmp_path / "two.nii.gz")
    for low, high in ((0.05, 0.95), (1.0, 2.0)):
        stored = np.where(data[..., 0] > 0, high, low).astype(np.float32)
        nib.save(nib.Nifti1Image(stored, np.eye(4)), str(tmp_path / "soft.nii.gz"))
        assert np.array_equal(open_sequence(tmp_path / "soft.nii.gz").frame(0), data[..., 0] > 0)


def test_a_freesurfer_mgz_series_reads_as_its_nifti(tmp_path):
    """A 4D .mgz (gzipped MGH) gives the NIfTI's frames and world affine (its data length
    checked after decompression, as for .nii.gz, not against the compressed file's); cut
    short, it is refused in one message."""
    rng = np.random.default_rng(3)
    data = (rng.random((9, 8, 7, 3)) > 0.5).astype(np.uint8)
    affine = np.diag([1.0, -1.2, 2.5, 1.0])
    affine[:3, 3] = [4.0, 5.0, -6.0]
    nib.save(nib.MGHImage(data, affine), str(tmp_path / "seq.mgz"))
    seq = open_sequence(tmp_path / "seq.mgz")
    assert seq.n_frames == 3 and np.allclose(seq.affine, affine)
    for t in (2, 0, 1):
        assert np.array_equal(seq.frame(t), data[..., t] > 0)
    whole = (tmp_path / "seq.mgz").read_bytes()
    (tmp_path / "cut.mgz").write_bytes(whole[: len(whole) // 2])
    with pytest.raises(BadInput, match=r"cut.mgz: .*(truncated|ended before)"):
        open_sequence(tmp_path / "cut.mgz")


def test_a_header_in_metres_or_micrometres_gives_the_affine_in_mm(tmp_path, caplog):
    """The spatial unit of a NIfTI header scales its affine to world mm, in a 4D file and in
    a folder of 3D frames alike; "unknown" (as many tools write) is mm; a header whose unit
    gives voxels of micrometres or metres is named in a warning."""
    data = np.zeros((6, 6, 6, 2), dtype=np.uint8)
    data[2:4, 2:4, 2:4] = 1
    in_mm = np.diag([1.0, -1.2, 2.5, 1.0])
    in_mm[:3, 3] = [4.0, 5.0, -6.0]
    for unit, per_mm in (("meter", 1e-3), ("micron", 1e3), ("unknown", 1.0), ("mm", 1.0)):
        affine = in_mm.copy()
        affine[:3] *= per_mm
        image = nib.Nifti1Image(data, affine)
        image.header.set_xyzt_units(unit, "sec")
        nib.save(image, str(tmp_path / f"{unit}.nii.gz"))
        assert np.allclose(open_sequence(tmp_path / f"{unit}.nii.gz").affine, in_mm), unit
        frames = tmp_path / unit
        frames.mkdir()
        for t in range(2):
            frame = nib.Nifti1Image(data[..., t], affine)
            frame.header.set_xyzt_units(unit)
            nib.save(frame, str(frames / f"f{t}.nii.gz"))
        assert np.allclose(open_sequence(frames).affine, in_mm), unit
    assert "voxels of" not in caplog.text
    wrong = nib.Nifti1Image(data, np.diag([1e-3, 1e-3, 1.5e-3, 1.0]))
    wrong.header.set_xyzt_units("mm", "sec")  # an affine in metres labelled mm
    nib.save(wrong, str(tmp_path / "wrong.nii.gz"))
    assert np.allclose(open_sequence(tmp_path / "wrong.nii.gz").spacing, [1e-3, 1e-3, 1.5e-3])
    assert "wrong.nii.gz: voxels of 0.001 x 0.001 x 0.0015 mm (the header's spatial unit: mm)" \
        in caplog.text


def test_a_compressed_sequence_is_read_in_any_frame_order_without_decompressing_it_again(
        tmp_path):
    # a worker reads the reference frame, then frames far into the sequence, segment after
    # segment: plain gzip decompresses from the file's start at every step back, so the
    # reads would grow with the square of the frame count
    grid = np.indices((64, 64, 64)).transpose(1, 2, 3, 0)
    frames = np.stack([np.linalg.norm(grid - [32, 32, 20 + t / 2], axis=-1) < 12
                       for t in range(48)], axis=-1).astype(np.float32)
    nib.save(nib.Nifti1Image(frames, np.eye(4)), str(tmp_path / "seq.nii.gz"))
    seq = open_sequence(tmp_path / "seq.nii.gz")
    assert seq.frame(47).sum() == frames[..., 47].sum()  # every frame read once

    def alternating(first: int, second: int) -> float:
        started = time.perf_counter()
        for _ in range(20):
            seq.frame(first)
            seq.frame(second)
        return time.perf_counter() - started

    near = min(alternating(0, 1) for _ in range(2))
    far = min(alternating(0, 47) for _ in range(2))
    assert far < 4 * near + 0.05, (far, near)
