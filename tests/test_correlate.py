import shutil

import numpy as np
import pytest
from PIL import Image

from bladder4d.analysis import pearson_over_time
from bladder4d.analysis.correlation import breathing_phases, least_correlated, volume_noise
from bladder4d.errors import BadInput
from bladder4d.io import read_stage
from bladder4d.pipeline import correlate_stage


def test_pearson_identity_rescaling_and_constant_maps():
    rng = np.random.default_rng(0)
    base = rng.normal(size=50)
    maps = np.stack([base, base, 3 * base + 7, np.full(50, 2.0), rng.normal(size=50)])
    r = pearson_over_time(maps)
    assert r[0] == pytest.approx(1) and r[1] == pytest.approx(1) and r[2] == pytest.approx(1)
    assert np.isnan(r[3])
    assert abs(r[4]) < 0.5


def test_volume_phases_are_named_only_beyond_the_volumes_noise():
    rng = np.random.default_rng(1)
    t = np.arange(80)
    breathing = 100.0 + 10.0 * np.sin(2 * np.pi * t / 20)
    noise = rng.normal(scale=0.5, size=t.size)
    # the noise is read from the second differences, which a smooth motion barely has
    assert volume_noise(noise + 100.0) == pytest.approx(0.5, rel=0.3)
    assert volume_noise(breathing + noise) == pytest.approx(0.5, rel=0.3)
    phases, left_out = breathing_phases(breathing + noise)
    assert phases == {"max inspiration": int(np.argmin(breathing + noise)),
                      "max expiration": int(np.argmax(breathing + noise))} and not left_out
    # a rigid drift or a bladder pressed into another shape: the volume only wobbles
    phases, left_out = breathing_phases(noise + 100.0)
    assert phases == {}
    assert left_out == {"max inspiration": "within the volume's noise",
                        "max expiration": "within the volume's noise"}
    # filling from the rest frame: its smallest volume is the rest itself
    filling = np.linspace(100.0, 150.0, 30)
    phases, left_out = breathing_phases(filling)
    assert phases == {"max expiration": 29} and left_out == {"max inspiration": "at the rest frame"}
    assert breathing_phases(np.full(10, 5.0))[0] == {}


def test_the_least_correlated_frame_is_never_the_reference():
    assert least_correlated(np.array([1.0, 0.99, 0.9, 0.95])) == 2
    assert least_correlated(np.array([0.8, 1.0, 0.9]), reference=1) == 0
    assert least_correlated(np.array([1.0, 1.0, np.nan])) is None


def test_phantom_end_to_end_curves_pictures_and_series(tracked):
    import meshio

    out, summary, seq, truth, cfg = tracked
    corr = read_stage(out / "correlate" / "correlation.h5", "correlation")
    r = corr["correlation/geodesic"]
    assert r[0] == pytest.approx(1.0)
    # peaks of the breathing at frames 3 and 9, rest at 0 and 6 (period 6)
    assert r[3] < r[6] and r[9] < r[6] and r[3] < 0.995
    assert r[6] > 0.99
    for name in ("correlation.png", "regional.png", "maps.png"):
        img = Image.open(out / "correlate" / name)
        assert img.size[0] >= 800 and img.size[1] >= 500
    feats = read_stage(out / "features.h5", "features")
    back = meshio.read(out / "correlate" / "series" / "frame_0003.vtu")
    assert np.allclose(back.point_data["geodesic"], feats["geodesic"][3])
    assert np.allclose(back.points, feats["vertices"][3])
    pvd = (out / "correlate" / "series" / "series.pvd").read_text()
    assert pvd.count("<DataSet") == len(feats["frames"])
    assert (out / "correlate" / "report.html").stat().st_size > 10000
    csv = (out / "correlate" / "correlation.csv").read_text().splitlines()
    assert csv[0].startswith("frame,time_s,") and len(csv) == len(feats["frames"]) + 1


def test_bad_correlate_inputs(tracked, tmp_path):
    out = tracked[0]
    feats = out / "features.h5"
    with pytest.raises(BadInput, match="out of range"):
        correlate_stage([feats], tmp_path / "a", "geodesic", 0, 1, vertex_ids=(10**6,))
    with pytest.raises(BadInput, match="from the mesh"):
        correlate_stage([feats], tmp_path / "b", "geodesic", 0, 1, points=((1e4, 0, 0),))
    with pytest.raises(BadInput, match="expected a 'features' file"):
        correlate_stage([out / "track.h5"], tmp_path / "c", "geodesic", 0, 1)


def test_several_subjects_give_a_table_curves_and_a_report(tracked, tmp_path):
    import shutil

    out = tracked[0]
    for name in ("A", "B"):
        (tmp_path / name / "out").mkdir(parents=True)
        shutil.copy(out / "features.h5", tmp_path / name / "out" / "features.h5")
    summary = correlate_stage([tmp_path / n / "out" / "features.h5" for n in ("A", "B")],
                              tmp_path / "cmp", "geodesic", 0, 1)
    assert summary["subjects"] == ["A-out", "B-out"]  # distinct names, not "0_out"
    rows = (tmp_path / "cmp" / "subjects.csv").read_text().splitlines()
    assert rows[0].split(",")[:3] == ["subject", "frames", "min_correlation"]
    assert rows[1].startswith("A-out,12,") and len(rows) == 3
    page = (tmp_path / "cmp" / "report.html").read_text()
    assert 'href="A-out/report.html"' in page and "B-out" in page
    assert (tmp_path / "cmp" / "subjects.png").exists()


def test_a_single_frame_file_correlates_to_one(tracked, tmp_path):
    from bladder4d import pipeline

    out, _, seq, _, cfg = tracked
    single = tmp_path / "single.h5"
    pipeline.feature_stage(seq, single, cfg, None, out / "mesh.h5", None, None, None,
                           progress=False)
    summary = correlate_stage([single], tmp_path / "c", "geodesic", 0, 1)
    assert summary["frames"] == 1 and summary["min_correlation"] == pytest.approx(1.0)
    assert "by definition" in summary["note"]


def test_feature_segments_in_worker_processes_give_the_numbers_of_one(tracked, tmp_path,
                                                                        monkeypatch):
    """The feature stage's segments (each Laplace chain started afresh) in two worker
    processes and in one give the same features, to the Laplace solve's tolerance."""
    from bladder4d import pipeline
    from bladder4d.pipeline import feature

    out, _, seq, _, cfg = tracked
    monkeypatch.setattr(feature, "FIELD_SEGMENT_FRAMES", 3)
    one, two = tmp_path / "one.h5", tmp_path / "two.h5"
    for path, workers in ((one, 1), (two, 2)):
        pipeline.feature_stage(seq, path, cfg, out / "track.h5", None, None, "0:8", None,
                               progress=False, workers=workers)
    a, b = read_stage(one, "features"), read_stage(two, "features")
    assert list(b["frames"]) == list(range(8))
    assert np.allclose(a["geodesic"], b["geodesic"], rtol=1e-4, atol=0)
    assert np.array_equal(a["covariance/anisotropy"], b["covariance/anisotropy"])
    assert np.array_equal(a["mask_volume"], b["mask_volume"])


def test_the_reference_frame_correlates_to_exactly_one():
    rng = np.random.default_rng(1)
    for n in (7, 342, 1001):
        maps = rng.normal(size=(4, n)) * 3.7 + 1.2
        r = pearson_over_time(maps, reference=2)
        assert r[2] == 1.0
        assert np.allclose(r, [np.corrcoef(m, maps[2])[0, 1] for m in maps], atol=1e-12)


def test_an_organ_of_constant_volume_gets_no_volume_phase_but_its_least_correlated_frame(
        tracked, tmp_path):
    import h5py

    out = tracked[0]
    features = tmp_path / "features.h5"
    shutil.copy(out / "features.h5", features)
    with h5py.File(features, "r+") as fh:  # a bladder pressed into another shape: volume kept
        volume = fh["mask_volume"][()]
        wobble = np.random.default_rng(3).normal(scale=1e-3 * volume[0], size=len(volume))
        fh["mask_volume"][...] = volume[0] + wobble
    summary = correlate_stage([features], tmp_path / "corr", "geodesic", 0, 1)
    r = read_stage(tmp_path / "corr" / "correlation.h5", "correlation")["correlation/geodesic"]
    assert summary["phases"] == {"rest": 0, "lowest correlation": int(np.argmin(r))}
    assert summary["phases_left_out"] == {"max inspiration": "within the volume's noise",
                                          "max expiration": "within the volume's noise"}
    page = (tmp_path / "corr" / "report.html").read_text()
    assert "no max inspiration or max expiration" in page and "lowest correlation: frame" in page
