"""What every stage driver shares: output checks, progress bars, frame times."""

from __future__ import annotations

import sys

import numpy as np

from bladder4d.io.atomic import (
    refuse_input_as_output,
    writable_target,
)
from bladder4d.io.nifti import frame_files


def check_outputs(outputs, inputs) -> None:
    """Before any work: every output is a new path or a regular file (a symlink is written
    through), and none is one of the inputs or inside an input folder of frames."""
    for out in outputs:
        if out is not None:
            writable_target(out)
    expanded = []
    for source in inputs:
        files = frame_files(source) if source is not None else None
        expanded += [source] + (files or [])
    refuse_input_as_output(outputs, expanded)


def progress_bar(total: int, desc: str, enabled: bool):
    """A tqdm bar of ``total`` frames on stderr, shown on a terminal only."""
    from tqdm import tqdm

    # disable=None: tqdm shows the bar only on a terminal (clean logs in pipelines and on clusters)
    return tqdm(total=total, desc=desc, unit="frame", disable=None if enabled else True,
                file=sys.stderr,
                dynamic_ncols=True, leave=False)


def frame_times(seq, frames) -> np.ndarray:
    """Frame times in s (header interval), or frame indices when the header gives no unit."""
    step = seq.frame_interval if seq.frame_interval else 1.0
    return np.asarray(frames, dtype=np.float64) * step
