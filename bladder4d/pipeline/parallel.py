"""Segments of a sequence in worker processes, their per-frame results streamed back.

The tracking and the feature work on small tensors, where a second thread inside one process
gains little (measured on 2 cores: 1.2x for the tracking); independent segments of frames in
separate processes do better (1.4x). A stage splits its frames into segments whose
results do not depend on which process runs them, and :func:`run_segments` spreads them over
``workers`` spawned processes of ``threads`` threads each (both stages give each one thread).
Spawned, not forked: torch's thread pools do not survive a fork. A worker ends with its
parent, however the parent ends.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import multiprocessing
import os
import pickle
import queue
import threading
import traceback
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any

from bladder4d.errors import RunFailed

log = logging.getLogger("bladder4d")


def limit_threads(n: int) -> None:
    """Bound every thread pool to ``n``: torch's intra-op pool, numba's, and the BLAS/OpenMP
    pools (through threadpoolctl, which reaches libraries already loaded), and the environment
    for any started later. Oversubscribed pools on a shared node cost more than they give."""
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[name] = str(n)
    import numba
    from numba.np.ufunc import parallel as numba_parallel

    # numba reads NUMBA_NUM_THREADS again at each compile and refuses a value other than its
    # running pool's: before the pool starts, the pool is made n threads; once it runs (a
    # second call, a forked worker), the variable keeps its size and the pool is bounded
    if numba_parallel._is_initialized:
        os.environ["NUMBA_NUM_THREADS"] = str(numba.config.NUMBA_NUM_THREADS)
    else:
        os.environ["NUMBA_NUM_THREADS"] = str(n)
        numba.config.reload_config()
    import torch
    from threadpoolctl import threadpool_limits

    torch.set_num_threads(n)
    numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))
    threadpool_limits(limits=n)


def thread_budget() -> int:
    """The threads this process may use: torch's intra-op bound (``--threads`` sets it)."""
    import torch

    return torch.get_num_threads()


@contextlib.contextmanager
def single_thread(enabled: bool = True) -> Iterator[None]:
    """torch on one thread within (when ``enabled``), its thread count restored after."""
    import torch

    before = torch.get_num_threads()
    if enabled:
        torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


# what a worker may take, with room: measured 0.5 GB resident (tracking) and 0.7 GB (features)
# on a 37 mL heart
WORKER_MEMORY_BYTES = 1 << 30


def worker_count(wanted: int, meminfo: str = "/proc/meminfo") -> int:
    """At most ``wanted`` workers, and no more than the available memory holds at
    :data:`WORKER_MEMORY_BYTES` each (Linux's MemAvailable; where it cannot be read,
    ``wanted``): a laptop's many cores must not mean swapping."""
    try:
        with open(meminfo) as fh:
            kib = next(int(line.split()[1]) for line in fh if line.startswith("MemAvailable:"))
    except (OSError, StopIteration, ValueError, IndexError):
        return wanted
    fits = max(1, kib * 1024 // WORKER_MEMORY_BYTES)
    if fits < wanted:
        log.info("%d worker processes, not %d: %.1f GB of memory available", fits, wanted,
                 kib / 2**20)
    return min(wanted, fits)


def segments(items: Sequence, length: int) -> list[list]:
    """``items`` cut into consecutive runs of ``length`` (0: one run)."""
    items = list(items)
    if length <= 0:
        return [items] if items else []
    return [items[i:i + length] for i in range(0, len(items), length)]


_results: Any = None  # in a worker: the queue back to the parent


@functools.lru_cache(maxsize=4)
def worker_sequence(source, label: int | None, threshold: float):
    """In a worker, the sequence at ``source``, opened once for all the jobs it takes (its
    file stays open: a later segment's frames are read on from where the last one stopped).
    The parent checked the file before it started the workers: a worker does not decompress
    all of it once more to check it again."""
    from bladder4d.io import open_sequence

    return open_sequence(source, label=label, threshold=threshold, verify=False)


def report(item: Any) -> None:
    """In a worker, send one result to the parent (its ``on_result``)."""
    _results.put(("result", item))


class _Forward(logging.Handler):
    """A worker's log records, sent to the parent unformatted (template and arguments), so
    that the parent's filters (each warning once) and format apply."""

    def emit(self, record: logging.LogRecord) -> None:
        _results.put(("log", record.levelno, record.msg, record.args))


def _exit_with_parent() -> None:
    """End this worker when its parent process ends, however it ends: a parent killed
    (SIGKILL, or SIGTERM, which runs no cleanup) would otherwise leave its workers computing
    for nobody, each holding its memory, and then waiting forever on a full queue."""
    parent = multiprocessing.parent_process()
    if parent is not None:
        parent.join()  # returns when the parent is gone
        os._exit(1)


def _work(function: Callable, tasks, results, threads: int, level: int) -> None:
    global _results
    _results = results
    threading.Thread(target=_exit_with_parent, daemon=True).start()
    limit_threads(threads)
    log.handlers[:] = [_Forward()]
    log.setLevel(level)
    log.propagate = False
    while (job := tasks.get()) is not None:
        try:
            function(*job)
        except BaseException as exc:  # noqa: BLE001 - every failure goes to the parent
            try:
                pickle.dumps(exc)
            except Exception:  # an exception that does not pickle travels as its text
                exc = RunFailed(f"{type(exc).__name__}: {exc}")
            results.put(("error", exc, traceback.format_exc()))
            return
    results.put(("done",))


def run_segments(function: Callable, jobs: Iterable[tuple], *, expected: int, workers: int,
                 threads: int, on_result: Callable[[Any], None]) -> None:
    """Call ``function(*job)`` for every job in ``workers`` spawned processes (``threads``
    each), a free worker taking the next job; every :func:`report` in them comes to
    ``on_result`` here, in the order they are made, until ``expected`` have come.

    ``function`` must be importable (a module-level function). Fewer workers start where the
    memory would not hold them (:func:`worker_count`). Log records of the workers
    are logged here. A worker's exception is raised here (the others are stopped); a worker
    that dies (killed, out of memory) is a :class:`RunFailed`.
    """
    ctx = multiprocessing.get_context("spawn")
    tasks, results = ctx.Queue(), ctx.Queue()
    jobs = list(jobs)
    for job in jobs:
        tasks.put(job)
    workers = worker_count(max(1, min(workers, len(jobs))))
    for _ in range(workers):
        tasks.put(None)
    level = log.getEffectiveLevel()
    processes = [ctx.Process(target=_work, args=(function, tasks, results, threads, level),
                             daemon=True) for _ in range(workers)]
    for process in processes:
        process.start()
    received, finished = 0, 0
    try:
        while received < expected or finished < workers:
            try:
                message = results.get(timeout=1.0)
            except queue.Empty:
                dead = [p.exitcode for p in processes if p.exitcode not in (None, 0)]
                if dead:
                    raise RunFailed(f"a worker process died (exit code {dead[0]}; out of "
                                    "memory? try fewer --threads)") from None
                continue
            kind = message[0]
            if kind == "done" and finished + 1 == workers and received < expected:
                # a worker sends its results before its "done": nothing more will come
                raise RunFailed(f"the workers ended with {expected - received} of "
                                f"{expected} results missing")
            if kind == "result":
                received += 1
                on_result(message[1])
            elif kind == "log":
                log.log(message[1], message[2], *(message[3] or ()))
            elif kind == "error":
                log.debug("in a worker process:\n%s", message[2])
                raise message[1]
            else:
                finished += 1
    finally:
        for process in processes:
            if process.is_alive():
                process.terminate()
        for process in processes:
            process.join()
        # jobs that no worker will read (a stage stopped early) must not hold this process
        # at its exit, where the queue's feeder thread would wait to write them
        tasks.cancel_join_thread()
