import json
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
from click.testing import CliRunner

from bladder4d.cli import main

SUBCOMMANDS = ("phantom", "mesh", "track", "feature", "correlate", "run", "score", "batch")


def invoke(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_help_lists_every_subcommand():
    result = invoke("--help")
    assert result.exit_code == 0
    for name in SUBCOMMANDS:
        assert name in result.output


def test_usage_error_exits_2():
    assert invoke("mesh").exit_code == 2
    assert invoke("mesh", "x.nii", "--vertices", "abc").exit_code == 2
    assert invoke("nonsense").exit_code == 2


def _save(tmp_path, name, data, affine=None):
    path = tmp_path / name
    nib.save(nib.Nifti1Image(data, np.eye(4) if affine is None else affine), str(path))
    return path


def _one_line_error(result, *needles):
    assert result.exit_code == 1, result.output
    lines = [line for line in result.output.strip().splitlines() if line]
    assert len(lines) == 1 and "error" in lines[0] and "Traceback" not in result.output
    for needle in needles:
        assert needle in lines[0]


def test_bad_inputs_give_one_line_and_exit_1(tmp_path):
    cube = np.zeros((20, 20, 20), np.uint8)
    cube[5:15, 5:15, 5:15] = 1
    _one_line_error(invoke("mesh", tmp_path / "missing.nii.gz"), "not found")
    (tmp_path / "text.nii").write_text("not an image")
    _one_line_error(invoke("mesh", tmp_path / "text.nii"), "NIfTI")
    good = _save(tmp_path, "good.nii.gz", np.stack([cube] * 4, -1))
    truncated = tmp_path / "truncated.nii.gz"
    truncated.write_bytes(good.read_bytes()[: len(good.read_bytes()) // 2])
    _one_line_error(invoke("mesh", truncated, "--frame", 3))
    _one_line_error(invoke("mesh", _save(tmp_path, "flat.nii", np.ones((20, 20), np.uint8))),
                    "2-D")
    _one_line_error(invoke("mesh", _save(tmp_path, "five.nii",
                                         np.ones((8, 8, 8, 2, 2), np.uint8))), "5-D")
    seq = np.stack([cube, cube * 0, cube], -1)
    _one_line_error(invoke("mesh", _save(tmp_path, "empty.nii.gz", seq), "--frame", 1),
                    "frame 1", "empty")
    nan = cube.astype(np.float32)
    nan[0, 0, 0] = np.nan
    _one_line_error(invoke("mesh", _save(tmp_path, "nan.nii.gz", nan)), "NaN")
    labels = cube.copy()
    labels[5:10] = 2
    _one_line_error(invoke("mesh", _save(tmp_path, "labels.nii.gz", labels)), "--label")
    _one_line_error(invoke("mesh", _save(tmp_path, "labels2.nii.gz", labels), "--label", 7),
                    "label 7")
    g = np.indices((24, 24, 24)) - 11.5  # a torus: its handle is kept, yet an edge too
    torus = (np.hypot(g[0], g[1]) - 6.0) ** 2 + g[2] ** 2 <= 2.5**2  # short is refused first
    _one_line_error(invoke("mesh", _save(tmp_path, "torus.nii.gz", torus.astype(np.uint8)),
                           "--edge-length", 0.001), "give a longer edge")
    assert not list(tmp_path.glob("*_mesh.h5"))
    (tmp_path / "empty.txt").write_text("")
    (tmp_path / "words.txt").write_text("a b c\n")
    for points, needle in (("empty.txt", "3 columns"), ("words.txt", "not a table")):
        _one_line_error(invoke("feature", good, "--points", tmp_path / points,
                               "-o", tmp_path / "f.h5"), needle)
    assert not (tmp_path / "f.h5").exists()


def test_json_summary_is_the_only_stdout(tmp_path):
    cube = np.zeros((24, 24, 24), np.uint8)
    cube[4:20, 6:18, 8:16] = 1
    path = _save(tmp_path, "box.nii.gz", cube)
    result = CliRunner(mix_stderr=False).invoke(main, ["mesh", str(path), "--json",
                                                       "--vertices", "100"]) \
        if "mix_stderr" in CliRunner.__init__.__code__.co_varnames else \
        CliRunner().invoke(main, ["mesh", str(path), "--json", "--vertices", "100"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout.strip().splitlines()[-1] if hasattr(result, "stdout")
                         else result.output)
    assert len(result.stdout.strip().splitlines()) == 1
    assert summary["closed_manifold"] and (tmp_path / "box_mesh.h5").exists()


@pytest.mark.parametrize("name", SUBCOMMANDS)
def test_every_subcommand_documents_the_shared_options(name):
    result = invoke(name, "--help")
    assert result.exit_code == 0, result.output
    for option in ("--output", "--config", "--threads", "--quiet", "--json"):
        assert option in result.output, (name, option)


def test_python_m_bladder4d_runs_worker_processes(phantom_files, tmp_path):
    """``python -m bladder4d track`` with segments in two spawned worker processes (spawn
    skips a package's ``__main__``, so the command runs once)."""
    import subprocess
    import sys

    seq, _, _ = phantom_files
    cfg = tmp_path / "segments.toml"
    cfg.write_text(Path("configs/quick.toml").read_text()
                    + "\n[track]\nsegment_frames = 1\n")
    out = tmp_path / "track.h5"
    done = subprocess.run([sys.executable, "-m", "bladder4d", "track", str(seq), "--frames",
                           "0:3", "-o", str(out), "--config", str(cfg), "--threads", "2",
                           "-q", "--json"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["frames"] == 3 and out.exists()


def test_a_long_per_frame_list_is_shown_by_its_ends_on_stderr():
    from bladder4d.cli_options import SHOWN_VALUES, _human

    text = _human({"per_frame_mean_mm": [round(0.001 * t, 4) for t in range(400)],
                   "frames": [0, 1, 2]})
    assert "0.0, 0.001" in text and "0.398, 0.399] (400 values; --json for all)" in text
    assert "0.2," not in text and len(text.splitlines()[0]) < 200
    assert "  frames: [0, 1, 2]" in text  # a short list as it is
    assert SHOWN_VALUES < 400
    nested = _human({"stages": {"mesh": "computed", "seconds": 0.123456789}})
    assert nested == '  stages: {"mesh": "computed", "seconds": 0.1235}'
    records = _human({"self_check": [{"motion": "drift", "vertex_error_max_mm": 0.123456789},
                                     {"motion": "large", "error": "too small"}]})
    assert records == ('  self_check:\n    {"motion": "drift", "vertex_error_max_mm": 0.1235}'
                       '\n    {"motion": "large", "error": "too small"}')


def test_self_check_presets_are_checked_before_any_work(tmp_path):
    from bladder4d.cli import _presets

    assert _presets(None, None, ("breathing,drift", "large", "drift")) == (
        "breathing", "drift", "large")  # comma lists, repeated flags, each once in order
    result = invoke("run", tmp_path / "none.nii.gz", "-o", tmp_path / "out",
                    "--self-check", "breathing,wobble")
    assert result.exit_code == 2 and "'wobble' is not a motion preset" in result.output
    assert not (tmp_path / "out").exists()
    empty = invoke("run", tmp_path / "none.nii.gz", "-o", tmp_path / "out", "--self-check", " , ")
    assert empty.exit_code == 2 and "name a motion preset" in empty.output
    assert not (tmp_path / "out").exists()

