"""The track stage: a sequence and its frame-0 mesh -> track.h5, with checkpoints."""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from bladder4d.errors import BadInput
from bladder4d.io import open_sequence, write_stage
from bladder4d.io.nifti import frame_range
from bladder4d.mesh import QuadMesh
from bladder4d.pipeline.common import (
    Progress,
    check_outputs,
    checkpoint_to_continue,
    frame_times,
    time_unit,
    warnings_once,
)
from bladder4d.pipeline.mesh import mesh_frame, mesh_from, read_mesh

log = logging.getLogger("bladder4d")


def track_stage(source: Path, output: Path, config: dict, mesh_path: Path | None,
                frames_text: str | None, label: int | None, resume: bool,
                progress: bool = True, device: str = "cpu", strict_resume: bool = True,
                workers: int | None = None) -> dict:
    """Track ``source`` into ``output``. ``resume`` continues the checkpoint
    ``output.partial`` when it was made from the same inputs (content hashes), parameters
    and frames; another checkpoint is refused (``strict_resume``) or replaced with a warning.

    Anchored tracking on a CPU runs its segments (``track.segment_frames``) in up to
    ``workers`` processes (default: the thread bound, ``--threads``), one thread each, with
    the numbers of one process on one thread: a sequence of several segments gives the
    same track for any ``--threads``.
    """
    from bladder4d.config import track_options
    from bladder4d.pipeline.parallel import run_segments, single_thread, thread_budget
    from bladder4d.tracking.sequence import (
        TrackState,
        segment_jobs,
        smoothed_over_time,
        track_frames,
        warn_frames,
    )

    started = time.perf_counter()
    checkpoint = output.with_name(output.name + ".partial")
    check_outputs([output, checkpoint], [source, mesh_path])
    seq = open_sequence(source, label=label, threshold=config["input"]["threshold"])
    frames = frame_range(frames_text, seq.n_frames)
    if len(frames) < 2:
        raise BadInput(f"{source}: {len(frames)} frame(s) selected; tracking needs at least 2")
    if mesh_path is not None:
        mesh, mesh_record = read_mesh(mesh_path, with_quality=True)  # quality: for the report
    else:
        mesh, mesh_record, _ = mesh_from(source, config, frames[0], label)
    sources = [source] + ([mesh_path] if mesh_path else [])
    state = None
    ck = checkpoint_to_continue(checkpoint, "track", config, sources, resume=resume,
                                strict=strict_resume,
                                other_frames=lambda made: _other_frames(made, frames))
    if ck is not None:
        n = len(ck["frames"])
        momenta = ck.data.get("momenta", np.zeros((n, 0, 3)))  # absent: varying grids
        # a checkpoint holds the registrations; a finished file, those beside their
        # smoothing over time, which comes again once every frame is tracked
        registered = ck.data.get("trajectories_registered", ck["trajectories"])
        state = TrackState(list(ck["frames"].astype(int)), list(registered),
                           {k.split("/", 1)[1]: list(v) for k, v in ck.data.items()
                            if k.startswith("diagnostics/")
                            and k != "diagnostics/temporal_shift"}, list(momenta),
                           list(ck["affine_start"]))
        mesh = QuadMesh(registered[0], ck["faces"])
        log.info("resuming: %d of %d frames done (%s)", n, len(frames), checkpoint)

    made_from = mesh_frame(mesh_path) if mesh_path is not None and state is None else frames[0]
    if made_from != frames[0]:
        log.warning("%s: made from frame %d, but the tracking starts at frame %d, where its "
                    "vertices are taken to lie (--frames %d: to start there)", mesh_path,
                    made_from, frames[0], made_from)
    bar = Progress(len(frames), "track", progress, done=len(state.frames) if state else 0)

    def on_frame(st: TrackState) -> None:
        bar.update(st.frames[-1], contour_error_mm=st.diagnostics["error"][-1])
        if len(st.frames) % config["track"]["checkpoint_every"] == 0:
            _write_track(checkpoint, st, mesh, seq, config, sources, mesh_record)

    options = track_options(config)
    temporal = options.pop("temporal_smoothing")  # after every frame: smoothed_over_time
    parallel = options["mode"] == "anchored" and device == "cpu"
    every = segment_jobs(frames, options["segment_frames"]) if parallel else []
    done = set(state.frames) if state is not None else set()
    jobs = [job for job in every if not set(job[1:]) <= done]  # those with frames left
    workers = min(thread_budget() if workers is None else workers, len(jobs))
    try:
        # one thread per registration where the sequence has segments to share the threads
        # (resumed or not): the round-off, and so the result, is then that of any --threads
        # (L-BFGS turns round-off into differences of up to ~0.1 mm); a sequence of one
        # segment takes all threads (1.2x on 2)
        with warnings_once("track"), single_thread(len(every) > 1):
            if workers <= 1:
                state = track_frames(seq, mesh, frames, **options, state=state,
                                     on_frame=on_frame, device=device)
            else:  # the reference frame here, the segments in worker processes
                state = track_frames(seq, mesh, frames[:1], **options, state=state,
                                     on_frame=on_frame, device=device)

                def merge(result: TrackState) -> None:
                    state.extend(result)
                    on_frame(state)

                run_segments(_track_job, [
                    (source, label, config["input"]["threshold"], mesh.vertices, mesh.faces,
                     job, options, state.only(job)) for job in jobs],
                    expected=sum(t not in state.frames for job in jobs for t in job),
                    workers=workers, threads=1, on_result=merge)
            state = state.ordered()
            warn_frames(state, seq)
    finally:
        bar.close()
    if len(state.frames) < 2:
        raise BadInput(f"{source}: every frame after the reference is empty (no voxel inside "
                       "the mask): nothing to track")
    if temporal == "auto":
        state = smoothed_over_time(state, mesh)
    _write_track(output, state, mesh, seq, config, sources, mesh_record)
    checkpoint.unlink(missing_ok=True)
    err = np.array(state.diagnostics["error"])
    return {"output": str(output), "frames": len(state.frames), "vertices": len(mesh.vertices),
            "error_mean_mm": float(err[1:].mean()), "error_last_mm": float(err[-1]),
            "error_max_mm": float(np.max(state.diagnostics["error_max"])),
            "inverted_quads": int(np.sum(state.diagnostics["inverted_quads"])),
            **state.scales,
            "seconds_per_frame": float(np.mean(state.diagnostics["seconds"][1:])),
            "seconds": time.perf_counter() - started}


def _track_job(source: Path, label: int | None, threshold: float, vertices: np.ndarray,
               faces: np.ndarray, frames: list[int], options: dict, state) -> None:
    """In a worker process: track one segment (``frames`` = [reference, *segment]) and
    report each frame's results."""
    from bladder4d.pipeline.parallel import report, worker_sequence
    from bladder4d.tracking.sequence import track_frames

    seq = worker_sequence(source, label, threshold)
    track_frames(seq, QuadMesh(vertices, faces), frames, **options, state=state,
                 on_frame=lambda st: report(st.only([st.latest])))


def _other_frames(ck, frames: range) -> str | None:
    """Why checkpoint ``ck``'s frames cannot be continued by ``frames`` (None when they can):
    the same first frame, and only frames of these."""
    done = [int(t) for t in ck["frames"]]
    if done[0] != frames[0] or not set(done) <= set(frames):
        return f"other frames ({min(done)}..{max(done)})"
    return None


def _write_track(path, state, mesh, seq, config, sources, mesh_record):
    state = state.ordered()
    data = {"trajectories": np.stack(state.trajectories), "faces": mesh.faces,
            "frames": np.array(state.frames, dtype=np.int64), "affine": seq.affine,
            "grid_shape": np.array(seq.shape), "time": frame_times(seq, state.frames),
            "skipped_frames": np.array(sorted(state.skipped), dtype=np.int64)}
    for key, values in state.diagnostics.items():
        data[f"diagnostics/{key}"] = np.array(values)
    data["error"] = data["diagnostics/error"]  # the contract's /error: mean contour distance
    data["affine_start"] = np.stack(state.affines)
    if len({m.shape for m in state.momenta}) == 1:  # grid controls of sequential mode vary
        data["momenta"] = np.stack(state.momenta)
    if state.control_vertices is not None:
        data["control_vertices"] = state.control_vertices
    if state.registered is not None:  # smoothed over time: each frame's registration too
        data["trajectories_registered"] = np.stack(state.registered)
    write_stage(path, "track", data, config=config, sources=sources,
                attrs={"mesh_quality": mesh_record, "n_frames_sequence": seq.n_frames,
                       "voxel_size_mm": [float(s) for s in seq.spacing],
                       **state.scales,  # the length scales used (mm)
                       **{f"temporal_{k}": v for k, v in state.temporal.items()}},
                units={"time": time_unit(seq)})
