"""What every stage driver shares: output checks, progress, warnings once, frame times."""

from __future__ import annotations

import contextlib
import logging
import re
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from bladder4d.errors import BadInput
from bladder4d.io.atomic import (
    refuse_input_as_output,
    writable_target,
)
from bladder4d.io.nifti import frame_files
from bladder4d.io.stagefile import StageFile, inputs_differ, read_stage

log = logging.getLogger("bladder4d")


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


def checkpoint_to_continue(checkpoint: Path, stage: str, config: dict, sources: list[Path],
                           *, resume: bool, strict: bool,
                           other_frames: Callable[[StageFile], str | None]
                           ) -> StageFile | None:
    """The ``stage`` checkpoint a stage continues, or None: none without ``resume`` (a
    warning names one left by an unfinished run), or when it was made from other inputs
    (content hashes), parameters or frames (``other_frames``: why its frames do not fit, or
    None) - then refused when ``strict``, else replaced with a warning."""
    if not checkpoint.exists():
        return None
    if not resume:
        log.warning("%s: an unfinished run exists; --resume continues it", checkpoint)
        return None
    made = read_stage(checkpoint, stage)
    foreign = inputs_differ(made, config, sources) or other_frames(made)
    if foreign and strict:
        raise BadInput(f"{checkpoint}: a checkpoint of {foreign}; delete it (or rerun "
                       "without --resume) to start afresh")
    if foreign:
        log.warning("%s: a checkpoint of %s; starting afresh", checkpoint, foreign)
        return None
    return made


class Progress:
    """Frame progress of a stage on stderr. On a terminal, a tqdm bar; elsewhere (a SLURM
    log, a pipe) one line every ``every`` frames or ``seconds`` seconds and at the end: frame,
    the figures given to :meth:`update`, elapsed time and ETA. Nothing when not ``enabled``."""

    def __init__(self, total: int, stage: str, enabled: bool, *, done: int = 0,
                 every: int = 10, seconds: float = 30.0):
        self.total, self.stage, self.enabled = total, stage, enabled
        self.done, self.every, self.seconds = done, every, seconds
        self.started = self.last = time.perf_counter()
        self.first = done
        self.bar = None
        if enabled and sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=stage, unit="frame", initial=done,
                            file=sys.stderr, dynamic_ncols=True, leave=False)

    def update(self, frame: int, **figures: float) -> None:
        """One more frame (``frame``, its index in the sequence) is done."""
        self.done += 1
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix(frame=frame, **{k: f"{v:.3f}" for k, v in figures.items()})
            return
        now = time.perf_counter()
        if not self.enabled or not (self.done % self.every == 0 or self.done == self.total
                                    or now - self.last >= self.seconds):
            return
        self.last = now
        elapsed = now - self.started
        rate = elapsed / max(self.done - self.first, 1)
        shown = "".join(f", {k} {v:.3f}" for k, v in figures.items())
        print(f"bladder4d {self.stage}: frame {frame} ({self.done}/{self.total}, "
              f"{100 * self.done / self.total:.0f} %){shown}, {_duration(elapsed)} elapsed, "
              f"ETA {_duration(rate * (self.total - self.done))}", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _duration(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.1f} min"


@contextlib.contextmanager
def warnings_once(stage: str) -> Iterator[None]:
    """Within a stage, each kind of warning (the same message template, e.g. "kept the
    largest of N components" on every frame) is shown once; at the end one line says how
    many times it came."""
    counts: dict[str, int] = {}

    class Once(logging.Filter):
        def filter(self, record: logging.LogRecord) -> bool:
            if record.levelno != logging.WARNING:
                return True
            counts[record.msg] = counts.get(record.msg, 0) + 1
            return counts[record.msg] == 1

    once = Once()
    log.addFilter(once)
    try:
        yield
    finally:
        log.removeFilter(once)
        for template, n in counts.items():
            if n > 1:
                shown = re.sub(r"%[-+ #0-9.]*[sdfgrixe]", "...", template)
                log.warning("%s: the warning \"%s\" came %d times in all (shown once)",
                            stage, shown, n)


def time_unit(seq) -> str:
    """The unit of :func:`frame_times`: "s" when the header gives the frame interval's unit,
    else "frame"."""
    return "s" if seq.frame_interval else "frame"


def frame_times(seq, frames) -> np.ndarray:
    """Frame times in s (header interval), or frame indices when the header gives no unit."""
    step = seq.frame_interval if seq.frame_interval else 1.0
    return np.asarray(frames, dtype=np.float64) * step
