"""What a researcher reads: units in every file, a time axis that says what it is, phases
from the masks, a readable report, stable dataset names, and logs that work off a terminal."""

import html
import json
import re
import shutil

import h5py
import nibabel as nib
import numpy as np
import pytest
from click.testing import CliRunner

from bladder4d import pipeline
from bladder4d.cli import main
from bladder4d.io import read_stage
from tests.conftest import cube, known_motion_files


def invoke(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def without_units(path) -> list[str]:
    missing = []

    def visit(name, obj):
        if isinstance(obj, h5py.Dataset) and "units" not in obj.attrs:
            missing.append(name)

    with h5py.File(path) as fh:
        fh.visititems(visit)
    return missing


def test_every_dataset_of_every_stage_file_has_units(tracked, tmp_path):
    out, _, seq, truth, _ = tracked
    pipeline.score_stage(out / "track.h5", truth, tmp_path / "score.h5")
    files = [out / "mesh.h5", out / "track.h5", out / "features.h5",
             out / "correlate" / "correlation.h5", truth, tmp_path / "score.h5"]
    for path in files:
        assert not without_units(path), path.name
    track = read_stage(out / "track.h5", "track")
    assert track.units["time"] == "s" and track.units["trajectories"] == "mm"
    assert read_stage(out / "features.h5", "features").units["mask_volume"] == "mm^3"


def test_the_track_file_says_which_length_scales_it_used(tracked):
    """The automatic deformation kernel (0: from the mesh and the slices) is stored resolved,
    in mm, with the finest attachment width and its cells: what was used, not "0"."""
    from bladder4d.mesh import QuadMesh
    from bladder4d.tracking.sequence import tracking_scales

    out, _, seq, _, cfg = tracked
    stored = read_stage(out / "track.h5", "track")
    t = cfg["track"]
    assert t["kernel_width"] == 0  # automatic
    spacing = nib.load(str(seq)).header.get_zooms()[:3]
    expected = tracking_scales(QuadMesh(stored["trajectories"][0], stored["faces"]),
                               kernel_width=0.0, attachment_width=t["attachment_width"],
                               cell=t["attachment_cell"],
                               max_cells=t["attachment_max_cells"], voxel_mm=max(spacing))
    for key in ("kernel_width_mm", "attachment_width_mm", "attachment_cell_mm"):
        assert stored.attrs[key] == pytest.approx(expected[key], rel=1e-6)
    assert stored.attrs["kernel_width_mm"] > 0  # resolved, not the "automatic" 0


def test_phases_come_from_the_mask_volume_and_never_the_rest(tracked):
    out = tracked[0]
    feats = read_stage(out / "features.h5", "features")
    corr = read_stage(out / "correlate" / "correlation.h5", "correlation")
    phases = __import__("json").loads(corr.attrs["phases"])
    volume = feats["mask_volume"]
    voxels = np.array([tracked[2] and nib.load(tracked[2]).dataobj[..., t].sum()
                       for t in range(len(volume))])
    assert np.allclose(volume, voxels * 1.0)  # 1 mm voxels: the exact voxel counts
    assert phases["rest"] == 0
    assert phases["max inspiration"] == int(np.argmin(volume)) != 0
    assert "max expiration" not in phases or phases["max expiration"] != 0
    assert corr.attrs["phases_from"].startswith("mask")


def test_regional_curves_have_stable_names_and_descriptions(tracked):
    corr = read_stage(tracked[0] / "correlate" / "correlation.h5", "correlation")
    regional = sorted(k for k in corr.data if k.startswith("regional/"))
    assert regional == ["regional/most_deforming", "regional/most_stable"]
    assert all("vertex" in corr.descriptions[k] for k in regional)
    assert corr.units["deformation/strain_mean"] == "1"


def test_the_report_is_readable(tracked):
    page = (tracked[0] / "correlate" / "report.html").read_text()
    text = re.sub(r"<details><summary>Parameters.*?</details>", "", page, flags=re.S)
    text = re.sub(r'src="data:image/png;base64,[^"]*"', "", text)
    assert not re.search(r"\d\.\d{6,}", text), "unformatted floats"
    assert "{" not in re.sub(r"<style>.*?</style>", "", text, flags=re.S)  # no dictionaries
    assert "Tracking: mean contour error" in text and " mm" in text
    assert "Tracking: smoothed over time" in text  # the 12 frames' shift, mean and largest
    kernel = read_stage(tracked[0] / "track.h5", "track").attrs["kernel_width_mm"]
    assert re.search(rf"deformation kernel {kernel:.3g} mm \(automatic", text)
    assert "Mesh quality" in text and "Phases" in text and "mask" in text
    assert "the mask surface within" in text  # both ways: what the mesh cuts off too
    assert "Organ size against the voxels" in text and "small for its voxels" not in text
    assert "Working grid of the feature" not in text  # the image's own voxels
    assert text.count("<figcaption>") == text.count("<figure>") == 4
    for link in ("correlation.csv", "series/series.pvd"):
        assert f'href="{link}"' in text
    assert "<details><summary>Parameters" in page


def test_frames_are_named_by_their_number_in_the_sequence(phantom_files, tmp_path):
    """A run of --frames 3:8 names each frame by its number in the sequence, not by its row
    of the files: the lowest correlation, the phases, the worst contour error; and the report
    says how far the contour lies from the mesh."""
    seq, _, _ = phantom_files
    result = invoke("run", seq, "-o", tmp_path / "out", "--config", "configs/quick.toml",
                    "--frames", "3:8", "-q", "--json")
    assert result.exit_code == 0, result.output
    corr = read_stage(tmp_path / "out" / "correlate" / "correlation.h5", "correlation")
    frames = corr["frames"]
    assert list(frames) == [3, 4, 5, 6, 7]
    lowest = int(frames[np.argmin(corr["correlation/geodesic"])])
    assert set(json.loads(corr.attrs["phases"]).values()) <= set(frames.tolist())
    page = html.unescape((tmp_path / "out" / "correlate" / "report.html").read_text())
    assert re.search(rf"r = [0-9.]+ at frame {lowest}\b", page)
    assert "rest: frame 3" in page and "with frame 3's" in page
    feats = read_stage(tmp_path / "out" / "features.h5", "features")
    worst = int(frames[np.argmax(feats["track_error"])])
    assert re.search(rf"worst [0-9.]+ mm at frame {worst}\b", page)
    assert feats["track_error_back"].shape == (5,)
    assert "Tracking: the contour's distance to the mesh" in page
    assert "the mesh reaches the whole contour" in page
    again = invoke("correlate", tmp_path / "out" / "features.h5", "-o", tmp_path / "c", "-q",
                   "--json")
    assert json.loads(again.output.strip().splitlines()[-1])["min_correlation_frame"] == lowest


def test_a_header_without_a_time_unit_gives_frames(phantom_files, tmp_path):
    seq, _, cfg = phantom_files
    image = nib.load(seq)
    data = np.asarray(image.dataobj)[..., :4]
    plain = tmp_path / "plain.nii.gz"
    nib.save(nib.Nifti1Image(data, image.affine), str(plain))  # no xyzt units
    result = invoke("run", plain, "-o", tmp_path / "out", "--config", "configs/quick.toml",
                    "-q")
    assert result.exit_code == 0, result.output
    feats = read_stage(tmp_path / "out" / "features.h5", "features")
    assert feats.units["time"] == "frame"
    header = (tmp_path / "out" / "correlate" / "correlation.csv").read_text().splitlines()[0]
    assert header.startswith("frame,") and "time_s" not in header


def test_progress_lines_and_warnings_once_off_a_terminal(tracked, tmp_path):
    out, _, seq, _, _ = tracked
    image = nib.load(seq)
    data = np.asarray(image.dataobj).copy()
    data[1:4, 1:4, 1:4, :] = 1  # a speck in every frame: "kept the largest" each time
    specks = tmp_path / "specks.nii.gz"
    nib.save(nib.Nifti1Image(data, image.affine, image.header), str(specks))
    shutil.copy(out / "track.h5", tmp_path / "track.h5")
    result = invoke("feature", specks, "-t", tmp_path / "track.h5", "-o",
                    tmp_path / "features.h5", "--config", "configs/quick.toml")
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    progress = [line for line in lines if line.startswith("bladder4d feature: frame")]
    assert len(progress) == 2  # every 10 frames and at the end of 12
    assert "(10/12, 83 %)" in progress[0] and "ETA" in progress[0]
    assert "(12/12, 100 %)" in progress[1]
    assert sum("kept the largest" in line for line in lines) == 2  # once, then the count
    assert any("came 12 times" in line for line in lines)


def test_a_truth_file_adds_the_vertex_error_to_the_report(tracked, tmp_path):
    out, _, _, truth, _ = tracked
    result = invoke("correlate", out / "features.h5", "--truth", truth, "-o", tmp_path / "c",
                    "--json")
    assert result.exit_code == 0, result.output
    corr = read_stage(tmp_path / "c" / "correlation.h5", "correlation")
    score = pipeline.score_stage(out / "track.h5", truth, None)
    assert np.allclose(corr["truth_error"], score["per_frame_mean_mm"], atol=1e-4)
    summary = json.loads(result.output)  # also in `run --truth`'s summary
    assert summary["vertex_error_worst_frame_mean_mm"] == pytest.approx(
        score["vertex_error_worst_frame_mean_mm"])
    assert summary["strain_error_relative"] == pytest.approx(score["strain_error_relative"])
    report = (tmp_path / "c" / "report.html").read_text()
    assert "Vertex error against the known motion" in report
    share = 100 * score["strain_error_relative"]
    assert f"off by {share:.3g} % of the true strain" in report
    for part in ("across", "along"):
        assert summary[f"vertex_error_{part}_mm"] == pytest.approx(
            score[f"vertex_error_{part}_mm"])
    assert f"{score['vertex_error_along_mm']:.3g} mm along it" in report


def test_score_takes_a_run_folder_for_its_track(tracked, tmp_path):
    out, _, _, truth, _ = tracked
    by_folder = invoke("score", out, truth, "-o", tmp_path / "a.h5", "--json")
    by_file = invoke("score", out / "track.h5", truth, "-o", tmp_path / "b.h5", "--json")
    assert by_folder.exit_code == 0, by_folder.output
    assert json.loads(by_folder.output) == {**json.loads(by_file.output),
                                            "output": str(tmp_path / "a.h5")}


def test_what_a_tracking_error_does_to_strain_and_maps_against_closed_forms():
    from bladder4d.analysis.known_motion import map_errors, relative, strain_errors

    v, f = cube(edge=10.0)
    s = 1.2  # the true motion scales the cube; the tracked vertices stay where they were
    true = np.stack([v, s * v])
    still = np.stack([v, v])
    got = strain_errors(f, still, true)
    # Green-Lagrange strain of a uniform stretch s: (s^2 - 1) / 2 on every edge
    assert np.allclose(got["strain_true"], [0.0, (s**2 - 1) / 2])
    assert np.allclose(got["strain_error"], got["strain_true"])
    assert np.allclose(got["area_change_true"], [0.0, s**2 - 1])
    assert np.allclose(got["area_ratio_error"], [0.0, s**2 - 1])
    assert relative(got["strain_error"], got["strain_true"]) == pytest.approx(1.0)
    exact = strain_errors(f, true, true)
    assert np.allclose(exact["strain_error"], 0) and np.allclose(exact["area_ratio_error"], 0)
    assert relative(np.zeros(2), np.zeros(2)) is None  # no motion: nothing to compare with
    # a map read 1 % high at every tracked vertex: a relative error of 0.01, and the same
    # correlation with frame 0 (Pearson's r is blind to a scale)
    rng = np.random.default_rng(0)
    maps = 1 + 0.1 * rng.random((3, 50))
    m = map_errors(1.01 * maps, maps)
    assert np.allclose(m["error"], 0.01)
    assert np.allclose(m["correlation_tracked"], m["correlation_true"])
    assert np.allclose(m["change_true"][0], 0) and (m["change_true"][1:] > 0.01).all()


def test_the_vertex_error_splits_across_and_along_the_surface_in_closed_form():
    from bladder4d.analysis.known_motion import across_and_along

    v, f = cube(offset=(-0.5, -0.5, -0.5), edge=10.0)  # centred: every normal is radial
    normal = v / np.linalg.norm(v, axis=1, keepdims=True)
    tangent = np.cross(normal, [0.0, 0.0, 1.0])
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    true = np.stack([v, v, v])
    tracked = np.stack([v, v + 0.3 * normal, v + 0.3 * normal - 0.4 * tangent])
    got = across_and_along(f, tracked, true)
    assert np.allclose(got["vertex_error_across"], [0.0, 0.3, 0.3])
    assert np.allclose(got["vertex_error_along"], [0.0, 0.0, 0.4])


def test_score_shows_what_the_tracking_error_does_to_the_features(tracked, tmp_path):
    from bladder4d.pipeline.feature import features_at

    out, _, _, truth, _ = tracked
    made = read_stage(out / "features.h5", "features")
    # the features computed again at the tracked vertices are the feature stage's own
    again = features_at(made, made["vertices"])
    assert np.allclose(again["geodesic"], made["geodesic"], rtol=1e-6)
    result = invoke("score", out, truth, "--features", "-o", tmp_path / "s.h5", "--json", "-q")
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output)
    plain = pipeline.score_stage(out / "track.h5", truth, None)
    # the same vertex error whether read from the track or the features file
    assert summary["per_frame_mean_mm"] == plain["per_frame_mean_mm"]
    # the worst frame's error, split across and along the surface: each part at most the
    # whole, and the whole at most their sum
    worst = summary["vertex_error_worst_frame_mean_mm"]
    across, along = summary["vertex_error_across_mm"], summary["vertex_error_along_mm"]
    assert 0 < across <= worst and 0 < along <= worst <= across + along
    assert summary["strain_error_relative"] == pytest.approx(plain["strain_error_relative"])
    assert 0 < summary["geodesic_error_relative"] < 0.02  # f read ~0.3 mm off: ~0.1-1 %
    assert summary["correlation_drop_true"] > 0 and summary["correlation_drop_tracked"] > 0
    score = read_stage(tmp_path / "s.h5", "score")
    assert score["geodesic_error"][0] < 1e-12 and score["strain_error"][0] < 1e-12  # frame 0
    assert not without_units(tmp_path / "s.h5")
    # the features are scored from a features file, not from the track alone
    refused = invoke("score", out / "track.h5", truth, "--features", "-o", tmp_path / "t.h5")
    assert refused.exit_code == 1 and "features file" in refused.output
    assert not (tmp_path / "t.h5").exists()


def test_a_rigid_motion_has_no_strain_to_be_relative_to():
    from bladder4d.analysis.known_motion import relative, strain_errors
    from bladder4d.geometry import rotation

    v, f = cube(edge=10.0)
    turned = v @ rotation(np.array([0.0, 0.0, 1.0]), 20.0).T + [1.0, -2.0, 0.5]
    got = strain_errors(f, np.stack([v, v + 0.1]), np.stack([v, turned]))
    assert got["strain_true"][1] < 1e-12 and got["strain_error"][1] < 1e-12
    assert relative(got["strain_error"], got["strain_true"]) is None


def test_score_of_a_rigid_drift_gives_the_strain_error_and_no_share_of_it(tmp_path):
    from bladder4d import phantom
    from tests.conftest import ball, quick_config

    organ = ball(36, 11.0) | ball(36, 7.0, centre=(17.5, 17.5, 26.0))  # a domed ball
    affine = np.diag([1.0, 1.0, 1.5, 1.0])
    motion = phantom.organ_motion(organ, affine, "drift", 3, 4)
    frames, out_affine = phantom.moving_frames(organ, affine, motion)
    known_motion_files(tmp_path, frames, out_affine, motion)
    pipeline.track_stage(tmp_path / "seq.nii.gz", tmp_path / "t.h5", quick_config(), None,
                         None, None, False, False)
    result = invoke("score", tmp_path / "t.h5", tmp_path / "truth.h5", "-o",
                    tmp_path / "s.h5", "--json")
    assert result.exit_code == 0, result.output
    def no_constant(name):
        raise AssertionError(f"{name} in the JSON summary")

    summary = json.loads(result.output, parse_constant=no_constant)  # strict JSON: no NaN
    assert summary["strain_error_relative"] is None  # a rigid motion has no strain
    assert summary["area_ratio_error_relative"] is None
    assert 0 < summary["strain_error_mean"] < 0.05
    score = read_stage(tmp_path / "s.h5", "score")
    assert np.all(score["strain_true"] < 1e-9)


def test_score_gives_the_error_of_the_affine_start_alone(tmp_path):
    """What the affine start alone gives is what tracking held to it gives (a prior that
    leaves the LDDMM step no room), and under breathing with a push the step lowers it."""
    from bladder4d import phantom
    from tests.conftest import ball, quick_config

    organ = ball(36, 11.0) | ball(36, 7.0, centre=(17.5, 17.5, 26.0))  # a domed ball
    affine = np.diag([1.0, 1.0, 1.5, 1.0])
    motion = phantom.organ_motion(organ, affine, "breathing", 3, 4)
    frames, out_affine = phantom.moving_frames(organ, affine, motion)
    seq, truth = known_motion_files(tmp_path, frames, out_affine, motion)
    scores = {}
    for name, regularity in (("tracked", None), ("held", 1e6)):
        cfg = quick_config()
        if regularity is not None:
            cfg["track"]["regularity"] = regularity
        pipeline.track_stage(seq, tmp_path / f"{name}.h5", cfg, None, None, None, False, False)
        scores[name] = pipeline.score_stage(tmp_path / f"{name}.h5", truth,
                                            tmp_path / f"{name}_score.h5")
    alone = scores["tracked"]["affine_start_worst_frame_mean_mm"]
    assert alone == pytest.approx(scores["held"]["vertex_error_worst_frame_mean_mm"], abs=1e-3)
    assert scores["tracked"]["vertex_error_worst_frame_mean_mm"] < 0.7 * alone
    per_frame = read_stage(tmp_path / "tracked_score.h5", "score")["affine_start_error_mean"]
    assert per_frame[0] == pytest.approx(0.0, abs=1e-6) and per_frame.max() == pytest.approx(alone)


def test_score_of_the_features_needs_the_sequence_they_were_made_from(tracked, tmp_path):
    out, _, _, truth, _ = tracked
    moved = tmp_path / "features.h5"
    shutil.copy(out / "features.h5", moved)
    with h5py.File(moved, "r+") as fh:  # as if the sequence had been moved away since
        sources = json.loads(fh.attrs["source"])
        fh.attrs["source"] = json.dumps([str(tmp_path / "gone.nii.gz"), *sources[1:]])
    result = invoke("score", moved, truth, "--features", "-o", tmp_path / "s.h5")
    assert result.exit_code == 1 and "gone.nii.gz" in result.output
    assert "is not found" in result.output and not (tmp_path / "s.h5").exists()


def test_the_self_check_scores_tracking_on_the_subjects_own_first_frame(tracked, tmp_path,
                                                                        monkeypatch):
    from bladder4d.pipeline import run as run_module
    from bladder4d.pipeline.score import true_positions

    source, out, seq, cfg = tracked[0], tmp_path / "out", tracked[2], tracked[4]
    shutil.copytree(source, out)
    summary = pipeline.run_all(seq, out, cfg, None, False, progress=False,
                               check_motions=("contraction",))
    assert summary["stages"]["track"] == "skipped (up to date)"  # the subject's own work kept
    [check] = summary["self_check"]
    assert (check["motion"], check["frame"], check["frames"]) == ("contraction", 0, 5)
    # the score is that of the self-check's own track against its own truth
    track_file = out / "self_check" / "contraction" / "track.h5"
    truth_file = out / "self_check" / "contraction" / "seq_truth.h5"
    scored = pipeline.score_stage(track_file, truth_file, None)
    assert check["vertex_error_worst_frame_mean_mm"] == scored["vertex_error_worst_frame_mean_mm"]
    # and tracking did its work: at most 35 % of the error of leaving the vertices at rest
    tr = read_stage(track_file, "track")
    frames = tr["frames"].astype(int)
    true = true_positions(tr, truth_file, tr["trajectories"], frames)
    at_rest = np.linalg.norm(true - tr["trajectories"][0], axis=-1).mean(1).max()
    assert at_rest > 0.5  # the motion moves the organ
    assert check["vertex_error_worst_frame_mean_mm"] < 0.35 * at_rest
    page = (out / "correlate" / "report.html").read_text()
    assert "Self-check on this anatomy: contraction" in page and "contraction motion" in page
    # asked again with a second motion: the first's phantom is the same, its stages up to
    # date; each motion has its own folder, score and row of the report
    made = track_file.stat().st_mtime_ns
    again = pipeline.run_all(seq, out, cfg, None, False, progress=False,
                             check_motions=("contraction", "drift"))
    assert track_file.stat().st_mtime_ns == made
    assert [c["motion"] for c in again["self_check"]] == ["contraction", "drift"]
    assert again["self_check"][0] == check
    drift = again["self_check"][1]
    scored = pipeline.score_stage(out / "self_check" / "drift" / "track.h5",
                                  out / "self_check" / "drift" / "seq_truth.h5", None)
    assert drift["vertex_error_worst_frame_mean_mm"] == scored["vertex_error_worst_frame_mean_mm"]
    assert 0 < drift["vertex_error_worst_frame_mean_mm"] < 0.35 * 7.0  # of a 7 mm drift
    page = (out / "correlate" / "report.html").read_text()
    assert "Self-check on this anatomy: contraction" in page
    assert "Self-check on this anatomy: drift" in page

    # an organ too small for the motion: named, and the subject's own results still come
    def too_small(*args, **kwargs):
        raise run_module.BadInput("the organ is too small for this motion")

    monkeypatch.setattr(run_module, "make_phantom", too_small)
    failed = pipeline.run_all(seq, out, cfg, None, False, progress=False,
                              check_motions=("large",))
    assert failed["self_check"] == [{"motion": "large",
                                     "error": "the organ is too small for this motion"}]
    assert "not made: the organ is too small" in (out / "correlate" / "report.html").read_text()


def test_on_thick_slices_the_self_check_draws_its_frames_half_a_voxel_off(tmp_path):
    from bladder4d.pipeline.run import SELF_CHECK_OFFSET, self_check
    from tests.conftest import quick_config

    cfg = quick_config()
    grid = np.indices((44, 36, 16)).astype(float)
    centre, axes = np.array([21.7, 17.4, 7.6]), np.array([14.0, 10.0, 4.0])  # voxels
    organ = (((grid - centre[:, None, None, None]) / axes[:, None, None, None]) ** 2).sum(0) < 1
    affine = np.diag([1.0, 1.0, 3.0, 1.0])  # 3 mm slices of 1 mm pixels
    nib.save(nib.Nifti1Image(organ.astype(np.uint8), affine), str(tmp_path / "mask.nii.gz"))
    check = self_check(tmp_path / "mask.nii.gz", tmp_path, cfg, None, "drift", False,
                       progress=False)
    assert check["grid_offset"] == SELF_CHECK_OFFSET == 0.5
    drawn = read_stage(tmp_path / "self_check" / "drift" / "seq_truth.h5",
                       "phantom_truth")["affine"]
    origin = np.linalg.solve(affine, drawn[:, 3])[:3]  # in the input's voxels
    assert np.allclose(origin - np.round(origin - 0.5), 0.5)  # whole voxels cropped, then half
    # the 7 mm drift is tracked: its error is a small share of leaving the vertices at rest
    assert 0 < check["vertex_error_worst_frame_mean_mm"] < 0.35 * 7.0
