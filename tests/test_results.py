"""What a researcher reads: units in every file, a time axis that says what it is, phases
from the masks, a readable report, stable dataset names, and logs that work off a terminal."""

import json
import re
import shutil

import h5py
import nibabel as nib
import numpy as np
from click.testing import CliRunner

from bladder4d import pipeline
from bladder4d.cli import main
from bladder4d.io import read_stage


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
    assert "Mesh quality" in text and "Phases" in text and "mask" in text
    assert "the mask surface within" in text  # both ways: what the mesh cuts off too
    assert "Organ size against the voxels" in text and "small for its voxels" not in text
    assert "Working grid of the feature" not in text  # the image's own voxels
    assert text.count("<figcaption>") == text.count("<figure>") == 4
    for link in ("correlation.csv", "series/series.pvd"):
        assert f'href="{link}"' in text
    assert "<details><summary>Parameters" in page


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
                    "-q")
    assert result.exit_code == 0, result.output
    corr = read_stage(tmp_path / "c" / "correlation.h5", "correlation")
    score = pipeline.score_stage(out / "track.h5", truth, None)
    assert np.allclose(corr["truth_error"], score["per_frame_mean_mm"], atol=1e-4)
    assert "Vertex error against the known motion" in (tmp_path / "c" / "report.html"
                                                        ).read_text()


def test_score_takes_a_run_folder_for_its_track(tracked, tmp_path):
    out, _, _, truth, _ = tracked
    by_folder = invoke("score", out, truth, "-o", tmp_path / "a.h5", "--json")
    by_file = invoke("score", out / "track.h5", truth, "-o", tmp_path / "b.h5", "--json")
    assert by_folder.exit_code == 0, by_folder.output
    assert json.loads(by_folder.output) == {**json.loads(by_file.output),
                                            "output": str(tmp_path / "a.h5")}
