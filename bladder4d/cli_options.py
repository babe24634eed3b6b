"""What every ``bladder4d`` subcommand shares: the options, the error handling, thread bounds
and default output names (the subcommands are in :mod:`bladder4d.cli`).

Conventions (every subcommand): ``-o/--output``, ``--config``, ``--threads``, ``-v/-q``, ``--json``
(one-line JSON summary on stdout; logs and progress on stderr). Exit codes: 0 success, 2 usage
error, 1 bad input or failed run (one-line message; traceback only with ``-v``), 130 after
Ctrl-C and 143 after SIGTERM (a cluster's time limit, ``kill``), each with one line.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import os
import signal
import sys
import threading
import traceback
from pathlib import Path

import click

from bladder4d.errors import BadInput, RunFailed
from bladder4d.pipeline.parallel import limit_threads

log = logging.getLogger("bladder4d")


def thread_count(threads: int | None) -> int | None:
    """The thread bound in force: ``--threads``, else ``$SLURM_CPUS_PER_TASK`` (checked)."""
    if threads:
        return threads
    text = os.environ.get("SLURM_CPUS_PER_TASK")
    if not text:
        return None
    if not text.strip().isdigit() or int(text) < 1:
        raise click.UsageError(f"SLURM_CPUS_PER_TASK={text!r} is not a positive whole number")
    return int(text)


class Terminated(BaseException):
    """SIGTERM arrived: raised in the main thread, so that the stage stops as after Ctrl-C
    (its worker processes stopped, no half-written output, its checkpoint kept)."""


def _terminated(signum, frame) -> None:
    raise Terminated


@contextlib.contextmanager
def _sigterm_stops_the_stage():
    """SIGTERM raises :class:`Terminated` within (the main thread only: elsewhere Python
    takes no handler), the previous handler restored after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    before = signal.signal(signal.SIGTERM, _terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, before)


def _setup(threads: int | None, verbose: int, quiet: bool) -> None:
    level = logging.ERROR if quiet else (logging.DEBUG if verbose > 1 else
                                         logging.INFO if verbose else logging.WARNING)
    logging.basicConfig(level=level, stream=sys.stderr, format="bladder4d: %(message)s",
                        force=True)
    n = thread_count(threads)
    if n:
        limit_threads(n)


def common(func):
    """Add the shared options and the error handling to a subcommand."""

    @click.option("-o", "--output", type=click.Path(), default=None,
                  help="Output path (default: next to the input).")
    @click.option("--config", "config_path", type=click.Path(), default=None,
                  help="TOML parameter file (see configs/paper.toml); flags override it.")
    @click.option("--threads", type=click.IntRange(1, 1024), default=None,
                  help="Bound on every thread pool (torch, numba, BLAS) and on the worker "
                       "processes of track and feature (default: $SLURM_CPUS_PER_TASK if "
                       "set, else all cores).")
    @click.option("-v", "--verbose", count=True, help="More logging; tracebacks on errors.")
    @click.option("-q", "--quiet", is_flag=True, help="Only errors on stderr; no progress bar.")
    @click.option("--json", "as_json", is_flag=True,
                  help="Print a one-line JSON summary on stdout.")
    @functools.wraps(func)
    def wrapper(*args, threads, verbose, quiet, as_json, **kwargs):
        try:
            _setup(threads, verbose, quiet)
        except click.UsageError as exc:
            click.echo(f"bladder4d: error: {exc.message}", err=True)
            sys.exit(2)
        kwargs["progress"] = not quiet
        name = click.get_current_context().info_name
        try:
            with _sigterm_stops_the_stage():
                summary = func(*args, **kwargs)
        except Terminated:
            click.echo(f"bladder4d {name}: terminated (SIGTERM); earlier outputs left intact",
                       err=True)
            sys.exit(143)
        except (BadInput, RunFailed) as exc:
            if verbose:
                traceback.print_exc()
            click.echo(f"bladder4d {name}: error: {exc}", err=True)
            sys.exit(1)
        except KeyboardInterrupt:
            click.echo(f"bladder4d {name}: interrupted; earlier outputs left intact", err=True)
            sys.exit(130)
        except click.exceptions.Exit:
            raise
        except click.ClickException:
            raise
        except Exception as exc:  # an unexpected failure is still a one-line error
            if verbose:
                traceback.print_exc()
            click.echo(f"bladder4d {name}: error: {type(exc).__name__}: {exc} "
                       "(run with -v for the traceback)", err=True)
            sys.exit(1)
        if summary is not None:
            if as_json:
                click.echo(json.dumps(summary, default=_json_default))
            elif not quiet:
                click.echo(_human(summary), err=True)

    return wrapper


def _json_default(value):
    import numpy as np

    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(type(value).__name__)


# a per-frame list longer than this is shown by its ends on stderr (all of it with --json)
SHOWN_VALUES = 12


def _four_digits(record: dict) -> dict:
    return {k: float(f"{v:.4g}") if isinstance(v, float) else v for k, v in record.items()}


def _human(summary: dict) -> str:
    lines = []
    for key, value in summary.items():
        gap = " "  # between the key and its value
        if isinstance(value, float):
            value = f"{value:.4g}"
        elif isinstance(value, dict):  # e.g. the stages: floats to 4 digits
            value = json.dumps(_four_digits(value), default=_json_default)
        elif value and isinstance(value, list) and all(isinstance(v, dict) for v in value):
            # e.g. the self-checks, one record a motion, each on a line of its own
            gap = ""
            value = "".join(f"\n    {json.dumps(_four_digits(v), default=_json_default)}"
                            for v in value)
        elif isinstance(value, list) and len(value) > SHOWN_VALUES:
            half = SHOWN_VALUES // 2
            value = (f"[{', '.join(map(str, value[:half]))}, ..., "
                     f"{', '.join(map(str, value[-half:]))}] ({len(value)} values; --json "
                     "for all)")
        lines.append(f"  {key}:{gap}{value}")
    return "\n".join(lines)


def default_output(source: str | Path, suffix: str) -> Path:
    """``seq.nii.gz`` + ``_track.h5`` -> ``seq_track.h5`` beside the input."""
    path = Path(source)
    stem = path.name
    for ext in (".nii.gz", ".nii", ".h5", ".ply", ".obj", ".stl", ".vtk", ".vtu", ".off"):
        if stem.lower().endswith(ext):
            stem = stem[: -len(ext)]
            break
    for stage in ("_mesh", "_track", "_features"):
        if stem.endswith(stage):
            stem = stem[: -len(stage)]
    return path.parent / f"{stem}{suffix}"
