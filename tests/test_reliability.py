"""Misuse through the CLI: one line on stderr, a non-zero exit, the inputs untouched and
nothing written; and the guarantees of resumes, symlinked outputs and failing writes."""

import os
import shutil
import stat
import subprocess
import sys

import h5py
import nibabel as nib
import numpy as np
import pytest
from click.testing import CliRunner

from bladder4d import pipeline
from bladder4d.cli import main
from bladder4d.io import read_stage


def invoke(*args, env=None):
    return CliRunner().invoke(main, [str(a) for a in args], env=env)


def snapshot(folder):
    """Every file below ``folder`` with its size, content digest and inode kind."""
    found = {}
    for root, dirs, files in os.walk(folder):
        for name in dirs + files:
            path = os.path.join(root, name)
            info = os.lstat(path)
            digest = (open(path, "rb").read() if stat.S_ISREG(info.st_mode) else
                      os.readlink(path) if stat.S_ISLNK(info.st_mode) else None)
            found[os.path.relpath(path, folder)] = (stat.S_IFMT(info.st_mode), digest)
    return found


def refused(result, *needles, code=1):
    """One line naming the problem, no traceback, exit ``code``."""
    assert result.exit_code == code, result.output
    lines = [line for line in result.output.strip().splitlines() if line]
    assert len(lines) == 1 and "error" in lines[0], result.output
    assert "Traceback" not in result.output and ".tmp" not in result.output
    for needle in needles:
        assert needle in lines[0], lines[0]


def check_refused(folder, *args, needles=(), code=1, env=None):
    """Run ``args``; it must be refused and leave ``folder`` exactly as it was."""
    before = snapshot(folder)
    refused(invoke(*args, env=env), *needles, code=code)
    assert snapshot(folder) == before


def cube_sequence(folder, name="cube.nii.gz", frames=3, value=1):
    data = np.zeros((24, 24, 24, frames), np.int16)
    data[5:19, 6:18, 7:17] = value
    path = folder / name
    nib.save(nib.Nifti1Image(data, np.eye(4)), str(path))
    return path


@pytest.fixture
def work(tracked, tmp_path):
    """A folder with a copy of the tracked phantom's files: seq, truth, mesh, track, features."""
    out, _, seq, truth, _ = tracked
    for name in ("mesh.h5", "track.h5", "features.h5"):
        shutil.copy(out / name, tmp_path / name)
    shutil.copy(seq, tmp_path / "seq.nii.gz")
    shutil.copy(truth, tmp_path / "truth.h5")
    return tmp_path


def test_an_output_that_is_an_input_is_refused(work):
    check_refused(work, "mesh", work / "seq.nii.gz", "-o", work / "seq.nii.gz",
                  needles=("overwrite the input",))
    check_refused(work, "score", work / "track.h5", work / "truth.h5", "-o", work / "track.h5",
                  needles=("overwrite the input",))
    os.link(work / "track.h5", work / "hard.h5")  # the same inode under another name
    check_refused(work, "score", work / "track.h5", work / "truth.h5", "-o", work / "hard.h5",
                  needles=("overwrite the input",))
    check_refused(work, "feature", work / "seq.nii.gz", "-t", work / "track.h5", "-o",
                  work / "track.h5", needles=("overwrite the input",))
    check_refused(work, "phantom", work / "new.nii.gz", "--from", work / "seq.nii.gz",
                  "--truth", work / "seq.nii.gz", needles=("overwrite the input",))
    frames = work / "frames"
    frames.mkdir()
    cube_sequence(frames, "f0.nii.gz", frames=1)
    check_refused(work, "mesh", frames, "-o", frames / "mesh.h5", needles=("input",))


def test_devices_are_refused_and_symlinks_written_through(work, tmp_path):
    null = os.stat("/dev/null")
    check_refused(work, "score", work / "track.h5", work / "truth.h5", "-o", "/dev/null",
                  needles=("a device",))
    assert os.stat("/dev/null").st_rdev == null.st_rdev and stat.S_ISCHR(
        os.stat("/dev/null").st_mode)
    real = tmp_path / "real" / "score.h5"
    real.parent.mkdir()
    link = tmp_path / "link.h5"
    link.symlink_to(real)
    result = invoke("score", work / "track.h5", work / "truth.h5", "-o", link, "-q")
    assert result.exit_code == 0, result.output
    assert link.is_symlink() and read_stage(real, "score").stage == "score"


def test_resume_refuses_a_checkpoint_of_another_sequence(phantom_files, tmp_path):
    seq_a, _, cfg = phantom_files
    cfg = {k: dict(v) for k, v in cfg.items()}
    seq_b = tmp_path / "b.nii.gz"
    cfg_b = {k: dict(v) for k, v in cfg.items()}
    cfg_b["phantom"]["noise"] = 0.05
    pipeline.make_phantom(seq_b, tmp_path / "b_truth.h5", cfg_b)
    mesh = tmp_path / "mesh.h5"
    pipeline.mesh_stage(seq_a, mesh, cfg, 0, None, None)
    pipeline.track_stage(seq_a, tmp_path / "a.h5", cfg, mesh, "0:2", None, False, False)
    (tmp_path / "a.h5").rename(tmp_path / "b_track.h5.partial")  # A's checkpoint, B's name
    quick = ("--config", "configs/quick.toml")
    check_refused(tmp_path, "track", seq_b, "-m", mesh, "--frames", "0:4", "--resume",
                  "-o", tmp_path / "b_track.h5", *quick, needles=("another input",))
    # the frames must continue too: a checkpoint of 0..1 cannot start frames 1..3
    (tmp_path / "b_track.h5.partial").rename(tmp_path / "a_track.h5.partial")
    check_refused(tmp_path, "track", seq_a, "-m", mesh, "--frames", "1:4", "--resume",
                  "-o", tmp_path / "a_track.h5", *quick, needles=("other frames",))


def test_correlate_checks_every_input_before_writing(work):
    (work / "junk.h5").write_text("not hdf5")
    check_refused(work, "correlate", work / "features.h5", work / "junk.h5", "-o",
                  work / "both", needles=("junk.h5",))
    # an earlier output survives a failing rerun, and is replaced whole by a good one
    assert invoke("correlate", work / "features.h5", "-o", work / "one", "-q").exit_code == 0
    (work / "one" / "stale.txt").write_text("from before")
    check_refused(work, "correlate", work / "features.h5", work / "junk.h5", "-o",
                  work / "one")
    assert invoke("correlate", work / "features.h5", "-o", work / "one", "-q").exit_code == 0
    assert not (work / "one" / "stale.txt").exists() and (work / "one" / "report.html").exists()
    check_refused(work, "correlate", work / "features.h5", "-o", work / "features.h5",
                  needles=("overwrite the input",))
    (work / "plain.txt").write_text("a file")
    check_refused(work, "correlate", work / "features.h5", "-o", work / "plain.txt",
                  needles=("is a file",))
    # a folder of other things is not replaced
    check_refused(work, "correlate", work / "features.h5", "-o", work,
                  needles=("holds the input",))


@pytest.mark.parametrize("text, needles", [
    ('[track]\nattachment = "magic"', ("track.attachment", "'varifold'")),
    ('[track]\nattachment = "varifolds"', ("did you mean 'varifold'",)),
    ("[track]\ntime_points = 0", ("track.time_points", ">= 2")),
    ("[track]\ncheckpoint_every = 0", ("track.checkpoint_every", ">= 1")),
    ("[feature]\nknn = 0", ("feature.knn", ">= 3")),
    ("[track]\nkernel_width = -5", ("track.kernel_width", ">= 0")),
    ("[track]\nkernal_width = 5.0", ("did you mean 'kernel_width'",)),
    ("[fetaure]\nknn = 4", ("did you mean 'feature'",)),
    ("[mesh]\nvertices = 10000000", ("mesh.vertices", "200000")),
    ("[mesh]\nextractions = 0", ("mesh.extractions", ">= 1")),
])
def test_every_config_value_is_checked_against_its_domain(tmp_path, text, needles):
    seq = cube_sequence(tmp_path)
    (tmp_path / "bad.toml").write_text(text)
    check_refused(tmp_path, "mesh", seq, "--config", tmp_path / "bad.toml", needles=needles)


def test_huge_meshes_are_refused_up_front(tmp_path):
    seq = cube_sequence(tmp_path)
    check_refused(tmp_path, "mesh", seq, "--vertices", 10_000_000, needles=("200000",))
    check_refused(tmp_path, "mesh", seq, "--edge-length", 0.01, needles=("200,000",))


@pytest.mark.parametrize("value", ["abc", "0"])
def test_a_bad_slurm_cpu_count_is_one_line(tmp_path, value):
    seq = cube_sequence(tmp_path)
    check_refused(tmp_path, "mesh", seq, env={"SLURM_CPUS_PER_TASK": value},
                  needles=("SLURM_CPUS_PER_TASK",), code=2)


def test_score_refuses_the_truth_of_another_sequence(work, tmp_path_factory):
    other = tmp_path_factory.mktemp("other")
    invoke("phantom", other / "seq.nii.gz", "--config", "configs/quick.toml", "--noise", 0.05,
           "-q")
    shutil.copy(other / "seq_truth.h5", work / "other_truth.h5")
    check_refused(work, "score", work / "track.h5", work / "other_truth.h5",
                  needles=("another sequence",))


def test_glob_inputs_frame_steps_and_export_checks(tmp_path):
    frames = tmp_path / "frames"
    frames.mkdir()
    data = np.asarray(nib.load(cube_sequence(tmp_path, frames=4)).dataobj)
    for t in range(4):
        nib.save(nib.Nifti1Image(data[..., t], np.eye(4)), str(frames / f"f{t}.nii.gz"))
    pattern = str(frames / "f*.nii.gz")
    result = invoke("mesh", pattern, "--vertices", 100, "-o", tmp_path / "m.h5", "-q")
    assert result.exit_code == 0, result.output
    result = invoke("track", pattern, "-m", tmp_path / "m.h5", "--frames", "0:4:2",
                    "-o", tmp_path / "t.h5", "-q")
    assert result.exit_code == 0, result.output
    assert list(read_stage(tmp_path / "t.h5", "track")["frames"]) == [0, 2]
    check_refused(tmp_path, "mesh", pattern, "--export", tmp_path / "x.stl",
                  needles=("x.stl", "export format"))
    check_refused(tmp_path, "track", pattern, "--frames", "0:4:0", needles=("step",))
    check_refused(tmp_path, "run", tmp_path / "missing.nii.gz", "-o", tmp_path / "out",
                  needles=("not found",))


def test_run_continues_a_killed_track_without_a_hint(tracked, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(tracked[0], out)
    _, _, seq, _, cfg = tracked
    done = read_stage(out / "track.h5", "track")
    (out / "track.h5").rename(out / "track.h5.partial")  # killed after its last checkpoint
    result = invoke("run", seq, "-o", out, "--config", "configs/quick.toml")
    assert result.exit_code == 0, result.output
    assert "--resume" not in result.output
    again = read_stage(out / "track.h5", "track")
    assert np.array_equal(again["diagnostics/seconds"], done["diagnostics/seconds"])
    assert not (out / "track.h5.partial").exists()


def test_run_tracks_the_frames_asked_for_and_redoes_what_other_frames_change(tracked,
                                                                               tmp_path):
    """`run --frames` meshes the first frame asked for and tracks only those frames (a frame
    whose segmentation failed can be left out); a run over other frames is not taken for
    an up-to-date one."""
    import json

    out = tmp_path / "out"
    shutil.copytree(tracked[0], out)
    _, _, seq, _, _ = tracked
    result = invoke("run", seq, "-o", out, "--config", "configs/quick.toml", "--frames",
                    "2:8:2", "--json", "-q")
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output.strip().splitlines()[-1])
    assert summary["stages"]["mesh"] == "computed" and summary["stages"]["track"] == "computed"
    track = read_stage(out / "track.h5", "track")
    assert list(track["frames"]) == [2, 4, 6]
    assert list(read_stage(out / "features.h5", "features")["frames"]) == [2, 4, 6]
    again = invoke("run", seq, "-o", out, "--config", "configs/quick.toml", "--frames",
                   "2:8:2", "--json", "-q")
    assert json.loads(again.output.strip().splitlines()[-1])["stages"]["track"] == (
        "skipped (up to date)")
    check_refused(tmp_path, "run", seq, "-o", tmp_path / "other", "--frames", "5:1",
                  needles=("no frames",))


def test_unwritable_outputs_name_the_output(work):
    (work / "plain").write_text("a file, not a folder")
    check_refused(work, "score", work / "track.h5", work / "truth.h5", "-o",
                  work / "plain" / "score.h5", needles=("plain/score.h5", "cannot write"))


def test_a_failing_write_keeps_the_previous_output(work):
    """A write that fails half way (the file size limit stands in for a full disk) leaves the
    earlier output as it was and no temporary file."""
    target = work / "again.h5"
    shutil.copy(work / "mesh.h5", target)
    before = snapshot(work)
    script = (
        "import resource, signal, sys\n"
        "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"
        "resource.setrlimit(resource.RLIMIT_FSIZE, (20000, 20000))\n"
        "from bladder4d.cli import main\n"
        "sys.argv = ['bladder4d'] + sys.argv[1:]\n"
        "main()\n")
    result = subprocess.run([sys.executable, "-c", script, "feature", str(work / "seq.nii.gz"),
                             "-t", str(work / "track.h5"), "--frames", "0:2", "-o",
                             str(target), "--config", "configs/quick.toml", "-q"],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 1, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "again.h5" in lines[0] and "cannot write" in lines[0], lines
    assert "Traceback" not in result.stderr and ".tmp" not in result.stderr
    assert snapshot(work) == before
    with h5py.File(target) as fh:
        assert fh.attrs["stage"] == "mesh"


def test_label_zero_and_negative_masks_are_explained(tmp_path):
    seq = cube_sequence(tmp_path)
    check_refused(tmp_path, "mesh", seq, "--label", 0, needles=("background",))
    negative = cube_sequence(tmp_path, "negative.nii.gz", value=-1)
    check_refused(tmp_path, "mesh", negative, needles=("no positive voxel",))


def test_run_refuses_a_single_frame_before_meshing_it(tmp_path):
    one = cube_sequence(tmp_path, "one.nii.gz", frames=1)
    check_refused(tmp_path, "run", one, "-o", tmp_path / "out",
                  needles=("1 frame(s) selected", "bladder4d mesh"))
    seq = cube_sequence(tmp_path)
    check_refused(tmp_path, "run", seq, "--frames", "2", "-o", tmp_path / "out",
                  needles=("1 frame(s) selected",))


def test_truncated_files_are_found_before_any_work(tmp_path):
    good = cube_sequence(tmp_path, frames=6)
    cut = tmp_path / "cut.nii.gz"
    cut.write_bytes(good.read_bytes()[: len(good.read_bytes()) * 2 // 3])
    check_refused(tmp_path, "mesh", cut, needles=("cut.nii.gz", "truncated"))  # frame 0 only
    raw = tmp_path / "raw.nii"
    nib.save(nib.load(good), str(raw))
    short = tmp_path / "short.nii"
    short.write_bytes(raw.read_bytes()[:-100])
    check_refused(tmp_path, "track", short, needles=("short.nii", "truncated"))


def test_worker_processes_are_bounded_by_the_available_memory(tmp_path):
    from bladder4d.pipeline.parallel import WORKER_MEMORY_BYTES, worker_count

    meminfo = tmp_path / "meminfo"
    kib = 3 * WORKER_MEMORY_BYTES // 1024 + 5
    meminfo.write_text(f"MemTotal:       99999999 kB\nMemAvailable:   {kib} kB\n")
    assert worker_count(8, str(meminfo)) == 3
    assert worker_count(2, str(meminfo)) == 2
    meminfo.write_text("MemAvailable:   10 kB\n")
    assert worker_count(8, str(meminfo)) == 1
    assert worker_count(8, str(tmp_path / "absent")) == 8


def test_thread_bounds_set_twice_leave_numba_compiling():
    """``limit_threads`` after numba was imported, and again with another count (an API user's
    second stage, a worker forked from a parent that used numba): numba still compiles, its
    pool bounded by the first count. Numba reads NUMBA_NUM_THREADS again at each compile and
    refuses a value other than its running pool's. In a fresh interpreter, so that numba's
    pool starts within the test."""
    code = (
        "import os, numba\n"
        "from bladder4d.pipeline.parallel import limit_threads\n"
        "limit_threads(1)\n"
        "numba.njit(lambda x: x + 1)(1)\n"
        "limit_threads(2)\n"
        "numba.njit(lambda x: x * 2)(2)\n"
        "print(numba.get_num_threads(), os.environ['NUMBA_NUM_THREADS'])\n")
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_NUM_THREADS"}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=env, timeout=120)
    assert done.returncode == 0, done.stderr.strip().splitlines()[-1]
    assert done.stdout.split() == ["1", "1"]


def test_a_feature_run_stopped_after_a_segment_continues_with_the_numbers_of_one_run(
        tracked, tmp_path, monkeypatch):
    """What a feature stage stopped after its first segment leaves (that segment's rows in
    OUT.partial) is continued by `--resume` (and by `run`) with the numbers of an
    uninterrupted run, the rows it holds not computed again, the rest in worker processes;
    a checkpoint of other parameters is refused by `--resume`."""
    import json

    from bladder4d.features import working_voxel
    from bladder4d.io import open_sequence
    from bladder4d.pipeline import feature as feature_module
    from bladder4d.pipeline.feature import _write_checkpoint, segment_features
    from bladder4d.pipeline.parallel import single_thread

    # segments of 4 of the 12 frames: two are left after the first, for two workers
    monkeypatch.setattr(feature_module, "FIELD_SEGMENT_FRAMES", 4)

    out, _, seq_path, _, cfg = tracked
    quick = ("--config", "configs/quick.toml", "--threads", 2)
    result = invoke("feature", seq_path, "-t", out / "track.h5", "-o", tmp_path / "whole.h5",
                    *quick, "-q")
    assert result.exit_code == 0, result.output
    whole = read_stage(tmp_path / "whole.h5", "features")  # uninterrupted
    track = read_stage(out / "track.h5", "track")
    seq = open_sequence(seq_path)
    traj = track["trajectories"]
    voxel_mm = working_voxel(seq.frame(0), seq.affine,
                             radius_factor=cfg["feature"]["radius_factor"],
                             max_cells=cfg["feature"]["max_cells"])
    first = range(4)
    with single_thread():  # as the stage runs each of several segments
        rows = dict(segment_features(seq, cfg, [(i, i, traj[i]) for i in first], traj[0],
                                     track["faces"], "cpu", None, voxel_mm))
    output = tmp_path / "features.h5"
    partial = tmp_path / "features.h5.partial"
    _write_checkpoint(partial, rows, list(first), track["frames"], cfg,
                      [seq_path, out / "track.h5"], {"working_voxel_mm": voxel_mm})

    other = tmp_path / "other.toml"
    other.write_text(open("configs/quick.toml").read() + "\n[feature]\nknn = 5\n")
    check_refused(tmp_path, "feature", seq_path, "-t", out / "track.h5", "-o", output,
                  "--resume", "--config", other, needles=("other parameters",))

    result = invoke("feature", seq_path, "-t", out / "track.h5", "-o", output, "--resume",
                    *quick, "--json", "-v")
    assert result.exit_code == 0, result.output
    assert f"resuming: {len(first)} of {len(traj)} frames done" in result.output
    assert not partial.exists()
    resumed = read_stage(output, "features")
    timings = {k for k in whole.data if k.endswith("seconds")}
    for key in set(whole.data) - timings - {"time"}:
        assert np.array_equal(resumed[key], whole[key]), key
    # the checkpoint's rows were read back, not computed again (their timings are its own)
    kept = np.array([rows[i]["diagnostics/seconds"] for i in first])
    assert np.array_equal(resumed["diagnostics/seconds"][:len(first)], kept)
    assert json.loads(result.output.strip().splitlines()[-1])["frames"] == len(traj)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_worker_processes_end_with_their_parent_however_it_is_killed(tmp_path):
    """A stage killed outright (SIGKILL, or SIGTERM, which runs no cleanup) leaves no worker
    computing on for nobody."""
    import signal
    import time

    code = ("import time\n"
            "from bladder4d.pipeline.parallel import run_segments\n"
            "run_segments(time.sleep, [(120,), (120,)], expected=2, workers=2, threads=1,\n"
            "             on_result=print)\n")
    for sig in (signal.SIGKILL, signal.SIGTERM):
        parent = subprocess.Popen([sys.executable, "-c", code])
        children = f"/proc/{parent.pid}/task/{parent.pid}/children"
        workers: list[int] = []
        deadline = time.time() + 60
        while len(workers) < 3 and time.time() < deadline:  # 2 workers + the resource tracker
            time.sleep(0.2)
            workers = [int(p) for p in open(children).read().split()]
        assert len(workers) >= 3, workers
        time.sleep(3)  # the workers have started their jobs
        parent.send_signal(sig)
        parent.wait(timeout=30)
        deadline = time.time() + 20
        alive = workers
        while alive and time.time() < deadline:
            time.sleep(0.2)
            alive = [p for p in alive if os.path.exists(f"/proc/{p}") and
                     open(f"/proc/{p}/stat").read().split()[2] != "Z"]
        assert not alive, (sig, alive)


CLI = [sys.executable, "-m", "bladder4d"]


def long_phantom(folder):
    """A 40-frame phantom (four segments of tracking) and its config, made by the CLI."""
    config = folder / "long.toml"
    config.write_text("[phantom]\nframes = 40\nperiod = 10\nshape = [48, 48, 48]\n")
    seq = folder / "seq.nii.gz"
    made = subprocess.run([*CLI, "phantom", str(seq), "--config", str(config), "-q"],
                          capture_output=True, text=True, timeout=300)
    assert made.returncode == 0, made.stderr
    return seq, config


def test_a_worker_error_early_in_a_long_sequence_ends_the_command(tmp_path):
    """A bad frame in the first segment fails its worker while the later segments' jobs are
    still queued: the command prints its one line and exits, not held at its exit by the
    queue waiting to hand those jobs on."""
    seq, config = long_phantom(tmp_path)
    image = nib.load(str(seq))
    data = np.asarray(image.dataobj).copy()
    data[0, 0, 0, 3] = 2  # frame 3 now reads as a label map
    bad = tmp_path / "bad.nii.gz"
    nib.save(nib.Nifti1Image(data, image.affine, image.header), str(bad))
    done = subprocess.run([*CLI, "track", str(bad), "-o", str(tmp_path / "t.h5"), "--config",
                           str(config), "--threads", "2", "-q"], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 1, done.stderr
    assert "frame 3 looks like a label map" in done.stderr.strip().splitlines()[-1]


def test_a_stage_sent_sigterm_stops_with_one_line_and_keeps_its_checkpoint(tmp_path):
    """SIGTERM (a cluster's time limit, `kill`) stops a stage as Ctrl-C does: one line on
    stderr, exit 143, no output written, the checkpoint left for --resume."""
    import signal
    import time

    seq, config = long_phantom(tmp_path)
    cli = CLI
    out = tmp_path / "track.h5"
    stage = subprocess.Popen([*cli, "track", str(seq), "-o", str(out), "--config", str(config),
                              "--threads", "2", "-q"], stderr=subprocess.PIPE, text=True)
    partial = tmp_path / "track.h5.partial"
    deadline = time.time() + 240
    while not partial.exists() and stage.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert partial.exists(), "no checkpoint written"
    stage.send_signal(signal.SIGTERM)
    _, stderr = stage.communicate(timeout=60)
    lines = [line for line in stderr.strip().splitlines() if line]
    assert stage.returncode == 143, stderr
    assert "terminated (SIGTERM)" in lines[-1] and "Traceback" not in stderr, stderr
    assert not out.exists() and partial.exists()
    assert not list(tmp_path.glob("*.tmp"))


def test_run_refuses_an_organ_too_thin_for_the_feature_before_tracking_it(tmp_path):
    """A plate two 1.5 mm slices thick meshes, but a 1 mm erosion leaves nothing of it: `run`
    says so after the mesh, not after the track's minutes."""
    data = np.zeros((30, 36, 12, 2), np.uint8)
    data[6:24, 5:31, 5:7] = 1
    seq = tmp_path / "plate.nii.gz"
    nib.save(nib.Nifti1Image(data, np.diag([1.0, 1.0, 1.5, 1.0])), str(seq))
    out = tmp_path / "out"
    refused(invoke("run", seq, "-o", out, "--config", "configs/quick.toml"),
            "erosion leaves nothing")
    assert (out / "mesh.h5").exists()  # checked on the organ as meshed (a wall: its lumen filled)
    assert not (out / "track.h5").exists() and not (out / "features.h5").exists()
