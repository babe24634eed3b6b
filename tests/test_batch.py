"""bladder4d batch on Snakemake and run --manifest: three small phantom subjects."""

from __future__ import annotations

import csv
import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from bladder4d import config, pipeline
from bladder4d.cli import main
from bladder4d.errors import BadInput
from bladder4d.io.stagefile import read_stage
from bladder4d.workflow import read_manifest

TINY = """
[phantom]
frames = 3
period = 2
shape = [48, 48, 48]

[mesh]
vertices = 150

[track]
contour_step = 2
max_iterations = 3
time_points = 6
"""

needs_snakemake = pytest.mark.skipif(importlib.util.find_spec("snakemake") is None,
                                     reason="snakemake not installed (pip install "
                                     "'bladder4d[batch]')")


@pytest.fixture(scope="module")
def subjects(tmp_path_factory):
    """A folder with three 3-frame phantoms, a tiny config and a manifest of them."""
    folder = tmp_path_factory.mktemp("subjects")
    (folder / "tiny.toml").write_text(TINY)
    cfg = config.load(folder / "tiny.toml")
    rows = ["subject\tsequence"]
    for name, period in (("s1", 2), ("s2", 3), ("s3", 2)):
        cfg["phantom"]["period"] = period
        pipeline.make_phantom(folder / "data" / f"{name}.nii.gz",
                              folder / "data" / f"{name}_truth.h5", cfg)
        rows.append(f"{name}\tdata/{name}.nii.gz")  # relative to the manifest
    (folder / "subjects.tsv").write_text("\n".join(rows) + "\n")
    return folder


def batch(*args):
    """The real command in a subprocess (Snakemake runs the stages as processes anyway)."""
    return subprocess.run([sys.executable, "-m", "bladder4d", "batch", *map(str, args)],
                          capture_output=True, text=True)


def mtimes(folder: Path) -> dict[str, int]:
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in folder.rglob("*.h5")}


# ----------------------------------------------------------------------------- manifest
def test_manifest_resolves_relative_paths_and_options(tmp_path):
    (tmp_path / "a.nii.gz").write_bytes(b"")
    (tmp_path / "c.toml").write_text("[track]\nmode = 'sequential'\n")
    (tmp_path / "m.csv").write_text("subject,sequence,label,config\n"
                                    "a,a.nii.gz,3,c.toml\n"
                                    "b,a.nii.gz,,\n")
    a, b = read_manifest(tmp_path / "m.csv")
    assert a.sequence == tmp_path / "a.nii.gz" and a.label == 3
    assert a.stage_options() == ["--label", "3", "--config", str(tmp_path / "c.toml")]
    assert b.label is None and b.config is None and b.stage_options() == []


def test_manifest_lists_every_problem(tmp_path):
    (tmp_path / "a.nii.gz").write_bytes(b"")
    (tmp_path / "bad.toml").write_text("[track]\nnot_a_key = 1\n")
    (tmp_path / "m.tsv").write_text("subject\tsequence\tlabel\tconfig\n"
                                    "a\ta.nii.gz\t\t\n"
                                    "a\tmissing.nii.gz\tx\t\n"
                                    "b c\ta.nii.gz\t\tbad.toml\n")
    with pytest.raises(BadInput) as info:
        read_manifest(tmp_path / "m.tsv")
    text = str(info.value)
    for needle in ("duplicate subject 'a'", "missing.nii.gz not found",
                   "'x' is not an integer", "'b c' is not a plain folder name",
                   "unknown parameter track.not_a_key"):
        assert needle in text
    assert "\n" not in text


def test_manifest_missing_column(tmp_path):
    (tmp_path / "m.csv").write_text("name,sequence\na,a.nii.gz\n")
    with pytest.raises(BadInput, match="missing column"):
        read_manifest(tmp_path / "m.csv")


def test_batch_refuses_bad_manifest_before_running(tmp_path):
    (tmp_path / "m.csv").write_text("subject,sequence\na,nowhere.nii.gz\n")
    result = CliRunner().invoke(main, ["batch", str(tmp_path / "m.csv"), "-o",
                                       str(tmp_path / "out")])
    assert result.exit_code == 1 and "nowhere.nii.gz not found" in result.output
    assert not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------- batch
@needs_snakemake
def test_dry_run_lists_jobs_and_runs_nothing(subjects, tmp_path):
    result = batch(subjects / "subjects.tsv", "-o", tmp_path / "out", "--config",
                   subjects / "tiny.toml", "--dry-run")
    assert result.returncode == 0, result.stderr
    for rule in ("mesh", "track", "feature", "correlate", "compare"):
        assert rule in result.stderr
    assert not list((tmp_path / "out").rglob("*.h5"))
    assert not (tmp_path / "out" / "summary.csv").exists()


@needs_snakemake
@pytest.mark.slow
def test_batch_runs_reruns_nothing_and_redoes_only_what_is_missing(subjects, tmp_path):
    out, manifest, tiny = tmp_path / "out", subjects / "subjects.tsv", subjects / "tiny.toml"
    first = batch(manifest, "-o", out, "--config", tiny, "--cores", 2)
    assert first.returncode == 0, first.stderr
    with open(out / "summary.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["subject"] for r in rows] == ["s1", "s2", "s3"]
    for row in rows:
        assert row["status"] == "done" and row["frames"] == "3"
        assert 0 < float(row["tracking_error_mm"]) < 1.0
        assert 0 < float(row["min_correlation"]) <= 1.0 and float(row["seconds"]) > 0
    for name in ("s1", "s2", "s3"):
        for file in ("mesh.h5", "track.h5", "features.h5", "correlate/report.html"):
            assert (out / name / file).is_file()
    assert (out / "compare" / "subjects.csv").is_file()

    before = mtimes(out)
    again = batch(manifest, "-o", out, "--config", tiny, "--cores", 2)
    assert again.returncode == 0, again.stderr
    assert mtimes(out) == before  # nothing recomputed

    (out / "s2" / "features.h5").unlink()
    third = batch(manifest, "-o", out, "--config", tiny, "--cores", 2)
    assert third.returncode == 0, third.stderr
    after = mtimes(out)
    changed = {k for k in after if after[k] != before.get(k)}
    # s2's feature and correlate stages, and the comparison across subjects that reads them
    assert {k for k in changed if not k.startswith("compare/")} == {
        "s2/features.h5", "s2/correlate/correlation.h5"}
    assert "compare/s2/correlation.h5" in changed

    # a track job killed mid-run (a cluster time limit) leaves its checkpoint: the rerun
    # continues it (here every frame is in it, so nothing is recomputed: same timings)
    done = read_stage(out / "s1" / "track.h5", "track")
    (out / "s1" / "track.h5").rename(out / "s1" / "track.h5.partial")
    fourth = batch(manifest, "-o", out, "--config", tiny, "--cores", 2)
    assert fourth.returncode == 0, fourth.stderr
    resumed = read_stage(out / "s1" / "track.h5", "track")
    assert np.array_equal(resumed["diagnostics/seconds"], done["diagnostics/seconds"])
    assert np.array_equal(resumed["trajectories"], done["trajectories"])
    assert not (out / "s1" / "track.h5.partial").exists()


@needs_snakemake
def test_one_broken_subject_does_not_stop_the_others(subjects, tmp_path):
    (subjects / "data" / "broken.nii.gz").write_text("not an image")
    manifest = tmp_path / "m.tsv"
    manifest.write_text("subject\tsequence\n"
                        f"s1\t{subjects / 'data' / 's1.nii.gz'}\n"
                        f"bad\t{subjects / 'data' / 'broken.nii.gz'}\n"
                        f"s3\t{subjects / 'data' / 's3.nii.gz'}\n")
    out = tmp_path / "out"
    result = batch(manifest, "-o", out, "--config", subjects / "tiny.toml", "--cores", 2)
    assert result.returncode == 1
    last = result.stderr.strip().splitlines()[-1]
    assert "1 of 3 subject(s) did not finish" in last and "bad" in last
    assert "not a readable NIfTI" in last and "logs/mesh.log" in last
    with open(out / "summary.csv") as fh:
        status = {r["subject"]: r["status"] for r in csv.DictReader(fh)}
    assert status == {"s1": "done", "bad": "failed", "s3": "done"}
    assert (out / "s3" / "correlate" / "correlation.h5").is_file()
    assert not (out / "bad" / "mesh.h5").exists()


# ----------------------------------------------------------------------------- job arrays
def test_run_one_manifest_row_from_the_array_index(subjects, tmp_path):
    out = tmp_path / "out"
    result = CliRunner().invoke(
        main, ["run", "--manifest", str(subjects / "subjects.tsv"), "-o", str(out),
               "--config", str(subjects / "tiny.toml"), "-q", "--json"],
        env={"SLURM_ARRAY_TASK_ID": "1"})
    assert result.exit_code == 0, result.output
    assert (out / "s2" / "track.h5").is_file() and (out / "s2" / "correlate").is_dir()
    assert not (out / "s1").exists() and not (out / "s3").exists()
    bad = CliRunner().invoke(main, ["run", "--manifest", str(subjects / "subjects.tsv"), "-o",
                                    str(out), "--index", "3"])
    assert bad.exit_code == 2 and "3 subjects" in bad.output
