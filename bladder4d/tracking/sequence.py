"""The sequence loop: track the frame-0 mesh through every frame, with checkpoints."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from bladder4d.errors import BadInput, RunFailed
from bladder4d.geometry import TriangleSurface
from bladder4d.io.nifti import Sequence
from bladder4d.mesh import QuadMesh, inverted_faces
from bladder4d.mesh.surface import largest_component, solid_surface
from bladder4d.tracking.attachments import Target
from bladder4d.tracking.register import grid_control_points, register

log = logging.getLogger("bladder4d")


@dataclass
class TrackState:
    """What a checkpoint holds: results of the finished frames and the warm start."""

    frames: list[int] = field(default_factory=list)
    trajectories: list[np.ndarray] = field(default_factory=list)
    diagnostics: dict[str, list[float]] = field(default_factory=dict)
    momenta: np.ndarray | None = None

    def add(self, t: int, vertices: np.ndarray, **diag: float) -> None:
        self.frames.append(t)
        self.trajectories.append(vertices)
        for key, value in diag.items():
            self.diagnostics.setdefault(key, []).append(float(value))


def track(
    seq: Sequence,
    mesh: QuadMesh,
    frames: range,
    config: dict,
    state: TrackState | None = None,
    on_frame: Callable[[TrackState], None] | None = None,
    device: str = "cpu",
) -> TrackState:
    """Track ``mesh`` (on frame ``frames[0]``) through ``frames`` of ``seq``.

    Mode ``anchored``: the first mesh is registered to every frame's contour, warm-started from
    the previous frame's momenta (no accumulation of errors). Mode ``sequential`` (the paper):
    frame t's tracked mesh is registered to frame t+1's contour. ``on_frame`` is called after each
    frame (checkpointing, progress). The registrations run on the torch ``device``. Returns the
    state with (T, N, 3) world-mm trajectories.
    """
    p = config["track"]
    smoothing = config["mesh"]["smoothing"]
    dtype = torch.float64 if p["dtype"] == "float64" else torch.float32
    centre = mesh.vertices.mean(0)  # registration runs in centred coordinates (float32 safety)
    faces_tri = mesh.triangles
    state = state or TrackState()
    done = set(state.frames)
    for t in frames:
        if t in done:
            continue
        started = time.perf_counter()
        # one cleaning of the frame serves both surfaces: the raw one (the contour error) and
        # the smoothed target, contoured like the t = 0 mesh
        solid = largest_component(seq.frame(t), f"{seq.name} frame {t}")
        raw = TriangleSurface(*solid_surface(solid, seq.affine))
        if not state.frames:
            dist = raw.distance(mesh.vertices)
            if dist.mean() > 2 * seq.spacing.max():
                raise BadInput(f"mesh does not lie on frame {t}'s surface (mean distance "
                               f"{dist.mean():.2f} mm): made from another sequence?")
            state.add(t, mesh.vertices.copy(), error=dist.mean(), error_max=dist.max(),
                      error_p95=np.percentile(dist, 95), loss=0.0, attachment=0.0,
                      iterations=0, seconds=time.perf_counter() - started, retries=0,
                      inverted_quads=0)
            if on_frame:
                on_frame(state)
            continue
        verts, tris = solid_surface(solid, seq.affine, smoothing, p["contour_step"])
        target = Target.from_surface(verts - centre, tris, p["attachment_width"], dtype,
                                     device, cell=p["attachment_cell"])
        start = mesh.vertices if p["mode"] == "anchored" else state.trajectories[-1]
        source = Target.from_surface(start - centre, faces_tri, p["attachment_width"], dtype,
                                     device)
        controls = None
        if p["controls"] == "grid":
            grid = grid_control_points(start - centre, p["control_spacing"], p["kernel_width"] / 2)
            controls = torch.as_tensor(grid, dtype=dtype, device=device)
        momenta = (None if state.momenta is None
                   else torch.as_tensor(state.momenta, dtype=dtype, device=device))
        if momenta is not None and controls is not None and len(momenta) != len(controls):
            momenta = None
        try:
            result = register(source, target, p, controls, momenta)
        except RunFailed as exc:
            raise RunFailed(f"{seq.name}: frame {t}: {exc}") from None
        vertices = result.vertices.double().cpu().numpy() + centre
        if not np.isfinite(vertices).all():
            raise RunFailed(f"{seq.name}: frame {t}: non-finite vertices")
        dist = raw.distance(vertices)
        inverted = inverted_faces(mesh, vertices)
        if len(inverted):
            log.warning("frame %d: %d inverted quads", t, len(inverted))
        state.momenta = result.momenta.double().cpu().numpy()
        state.add(t, vertices, error=dist.mean(), error_max=dist.max(),
                  error_p95=np.percentile(dist, 95), loss=result.loss,
                  attachment=result.attachment, iterations=result.iterations,
                  seconds=time.perf_counter() - started, retries=result.retries,
                  inverted_quads=len(inverted))
        if on_frame:
            on_frame(state)
    return state
