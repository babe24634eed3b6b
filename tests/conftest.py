"""Shared fixtures: a small phantom built in code; the shared real shapes (skip if absent)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bladder4d import config, pipeline

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"


def shared_file(relative: str) -> Path:
    path = SHARED / relative
    if not path.exists():
        pytest.skip(f"shared data {path} not found (../shared/data beside the checkout)")
    return path


def quick_config() -> dict:
    return config.load(REPO / "configs" / "quick.toml")


@pytest.fixture(scope="session")
def phantom_files(tmp_path_factory):
    """(sequence path, truth path, config) of a 12-frame 48^3 phantom: two breathing cycles."""
    folder = tmp_path_factory.mktemp("phantom")
    cfg = quick_config()
    seq, truth = folder / "seq.nii.gz", folder / "truth.h5"
    pipeline.make_phantom(seq, truth, cfg)
    return seq, truth, cfg


@pytest.fixture(scope="session")
def tracked(phantom_files, tmp_path_factory):
    """The phantom run through mesh -> track -> feature -> correlate once for all tests."""
    seq, truth, cfg = phantom_files
    out = tmp_path_factory.mktemp("run")
    summary = pipeline.run_all(seq, out, cfg, None, False, progress=False)
    return out, summary, seq, truth, cfg


def cube(offset=(0.0, 0.0, 0.0), edge: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """A closed quad cube of ``edge`` mm with a corner at ``offset`` * edge: vertices (8, 3)
    and outward quads (6, 4)."""
    v = (np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0],
                   [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float) + offset) * edge
    f = np.array([[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6],
                  [3, 0, 4, 7]])
    return v, f


def known_motion_files(folder: Path, frames: np.ndarray, affine: np.ndarray, motion,
                       name: str = "seq", truth_name: str = "truth") -> tuple[Path, Path]:
    """Frames (X, Y, Z, T) of a known ``motion`` on ``affine`` written as ``name``.nii.gz
    with their truth file ``truth_name``.h5 in ``folder``, as `phantom` writes them."""
    import nibabel as nib

    from bladder4d.io import write_stage

    seq, truth = folder / f"{name}.nii.gz", folder / f"{truth_name}.h5"
    nib.save(nib.Nifti1Image(frames, affine), str(seq))
    write_stage(truth, "phantom_truth", {**motion.to_arrays(), "affine": affine},
                sources=[seq])
    return seq, truth


def frog_organ(label: int, cfg: dict) -> tuple[np.ndarray, np.ndarray]:
    """The frog label map's organ ``label`` cleaned as `scripts/bench_track_real.py` cleans it:
    (mask (X, Y, Z) bool, affine); skips where ../shared/data is absent."""
    import nibabel as nib

    from scripts.bench_track_real import organ_mask

    image = nib.load(str(shared_file("frog/frog_labels.nii.gz")))
    return organ_mask(np.asarray(image.dataobj), image.affine, label, cfg)


def frog_known_motion(folder: Path, label: int, motion: str, grid: str, cfg: dict):
    """The frog's organ ``label`` moved by the ``motion`` preset over five frames (a cycle of
    eight: the peak the last), drawn on the benchmark grid ``grid`` (`bench_track_real.py`'s
    :func:`lattice`) and written with its truth into ``folder``: (sequence path, truth path,
    the motion)."""
    from bladder4d import phantom
    from scripts.bench_track_real import lattice

    mask, mask_affine = frog_organ(label, cfg)
    known = phantom.organ_motion(mask, mask_affine, motion, 5, 8)
    frames, affine = phantom.moving_frames(mask, mask_affine, known, grid_affine=lattice(grid))
    return (*known_motion_files(folder, frames, affine, known), known)


def worst_frame_errors(seq: Path, truth: Path, cfg: dict, key: str, values, folder: Path
                       ) -> dict:
    """{value: worst-frame mean vertex error (mm)} of `track` then `score` on ``seq`` against
    ``truth`` with ``cfg["track"][key]`` set to each of ``values`` in turn."""
    from bladder4d import pipeline

    worst = {}
    for value in values:
        cfg["track"][key] = value
        out = folder / f"{key}_{value}.h5"
        pipeline.track_stage(seq, out, cfg, None, None, None, False, False)
        worst[value] = max(pipeline.score_stage(out, truth, None)["per_frame_mean_mm"])
    return worst


def ball(n: int, radius: float, centre=None) -> np.ndarray:
    c = (n - 1) / 2 if centre is None else centre
    g = np.indices((n, n, n)).astype(float)
    return ((g - np.asarray(c, dtype=float).reshape(-1, 1, 1, 1) if np.ndim(c) else g - c) ** 2
            ).sum(0) <= radius**2
