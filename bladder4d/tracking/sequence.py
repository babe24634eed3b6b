"""The sequence loop: track the frame-0 mesh through every frame, with checkpoints."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np
import torch

from bladder4d.errors import BadInput, EmptyFrame, RunFailed
from bladder4d.geometry import (
    SMALL_ORGAN_VOXELS,
    TriangleSurface,
    quads_to_triangles,
    voxels_across,
)
from bladder4d.io.nifti import Sequence, voxel_sizes
from bladder4d.mesh import QuadMesh, inverted_faces
from bladder4d.mesh.quadmesh import vertex_normals
from bladder4d.mesh.surface import (
    border_voxels,
    finer_grid,
    has_thick_slices,
    solid_surface,
)
from bladder4d.mesh.topology import organ_surface, repaired_as
from bladder4d.tracking.attachments import Target
from bladder4d.tracking.register import grid_control_points, register, spread_vertices
from bladder4d.tracking.temporal import smooth_over_time

log = logging.getLogger("bladder4d")


@dataclass
class TrackState:
    """What a checkpoint holds: the results of the finished frames, in the order they were
    finished (:meth:`ordered` sorts them).

    ``affines`` are each frame's affine start (4, 4), world mm to world mm; ``momenta`` each
    frame's (C, 3) momenta at the affinely moved control points (zero at the reference frame):
    with the affine they give the frame's flow, and they warm-start the next frame.
    ``control_vertices`` (C,): the mesh vertices that are the control points (None: a grid).
    ``skipped``: the frames left out because their mask is empty; ``latest``: the frame
    finished or left out last (what a worker reports). ``registered``: once the trajectories
    are smoothed over time (:func:`smoothed_over_time`), each frame's registration as it
    was; ``temporal``: the smoother's strength and effective frames. ``scales``: the length
    scales (mm) the registrations used, the automatic ones resolved: ``kernel_width_mm``,
    ``attachment_width_mm`` (the finest) and ``attachment_cell_mm``."""

    frames: list[int] = field(default_factory=list)
    trajectories: list[np.ndarray] = field(default_factory=list)
    diagnostics: dict[str, list[float]] = field(default_factory=dict)
    momenta: list[np.ndarray] = field(default_factory=list)
    affines: list[np.ndarray] = field(default_factory=list)
    control_vertices: np.ndarray | None = None
    skipped: list[int] = field(default_factory=list)
    latest: int | None = None
    registered: list[np.ndarray] | None = None
    temporal: dict[str, float] = field(default_factory=dict)
    scales: dict[str, float] = field(default_factory=dict)

    @property
    def positions(self) -> np.ndarray:
        """(T, N, 3) world mm: the tracked vertices at every finished frame."""
        return np.stack(self.trajectories)

    def add(self, t: int, vertices: np.ndarray, affine: np.ndarray, momenta: np.ndarray,
            **diag: float) -> None:
        self.frames.append(t)
        self.latest = t
        self.trajectories.append(vertices)
        self.affines.append(affine)
        self.momenta.append(momenta)
        for key, value in diag.items():
            self.diagnostics.setdefault(key, []).append(float(value))

    def skip(self, t: int) -> None:
        """Leave frame ``t`` out (its mask is empty)."""
        self.skipped.append(t)
        self.latest = t

    def only(self, frames: Iterable[int]) -> TrackState:
        """The results of those of ``frames`` that are finished or left out (a worker's
        start, or the one frame it reports)."""
        frames = list(frames)
        rows = [self.frames.index(t) for t in frames if t in self.frames]
        return TrackState([self.frames[i] for i in rows],
                          [self.trajectories[i] for i in rows],
                          {k: [v[i] for i in rows] for k, v in self.diagnostics.items()},
                          [self.momenta[i] for i in rows], [self.affines[i] for i in rows],
                          self.control_vertices, [t for t in frames if t in self.skipped],
                          registered=(None if self.registered is None
                                      else [self.registered[i] for i in rows]),
                          temporal=dict(self.temporal), scales=dict(self.scales))

    def extend(self, other: TrackState) -> None:
        """Append the frames of ``other`` (results that came from a worker)."""
        for i, t in enumerate(other.frames):
            self.add(t, other.trajectories[i], other.affines[i], other.momenta[i],
                     **{k: v[i] for k, v in other.diagnostics.items()})
        for t in other.skipped:
            self.skip(t)

    def ordered(self) -> TrackState:
        """The finished frames in ascending order (frames are selected with a step > 0: the
        reference first), and the frames left out."""
        return self.only(sorted(self.frames + self.skipped))


def _shifted(affine: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """An affine about ``centre`` (the registration's origin) as a world affine, T A T^-1."""
    shift = np.eye(4)
    shift[:3, 3] = centre
    return shift @ affine @ np.linalg.inv(shift)


# the automatic deformation kernel in mean mesh edges: about 0.7 of the radius of a sphere of
# the organ's area at 342 vertices (docs/choices.md: chosen on ten organs under six known motions)
KERNEL_EDGES = 3.5
# below the voxel scale a contour is its mask's staircase: the attachment looks at least this
# many of the largest voxel sides, the automatic deformation kernel at least KERNEL_VOXELS of
# them (a narrower flow follows the staircase, which differs from frame to frame, as a slide
# along the surface), but at most KERNEL_GROWTH times its own KERNEL_EDGES edges (a tiny organ
# on 5 mm slices: a kernel as wide as the organ cannot follow its change of shape)
ATTACHMENT_VOXELS = 1.0
KERNEL_VOXELS = 4.0
KERNEL_GROWTH = 1.5


def tracking_scales(mesh: QuadMesh, *, kernel_width: float, attachment_width: float,
                    cell: float, max_cells: int, voxel_mm: float = 0.0) -> dict[str, float]:
    """The tracking's length scales in mm.

    The deformation kernel is ``kernel_width`` mm, or where 0, :data:`KERNEL_EDGES` mean mesh
    edges, raised towards :data:`KERNEL_VOXELS` voxels of ``voxel_mm`` (the largest voxel side)
    but by at most :data:`KERNEL_GROWTH` times: the prior's smoothness follows the organ's size
    (19 mm for a 37 mL heart meshed with 342 vertices), and on thick slices the slices' (12 mm
    instead of 8 for a 6 mL spleen on 3 mm slices, 12.5 instead of 20 on 5 mm).
    The attachment looks at ``attachment_width`` mm on cells of ``cell`` mm, both scaled
    together: down to 0.85 mesh edges on a small organ (no coarser than the mesh), but never
    below :data:`ATTACHMENT_VOXELS` voxels (a small organ on thick slices); up where the surface
    would hold more than ``max_cells`` cells (area / cell^2): the cost grows with the square
    of the cell count, so a liver is matched a little coarser instead of 10x slower.
    """
    v = mesh.vertices[mesh.faces]
    area = 0.5 * float(np.linalg.norm(np.cross(v[:, 2] - v[:, 0], v[:, 3] - v[:, 1]),
                                      axis=1).sum())
    corners = mesh.vertices[mesh.edges]
    edge = float(np.linalg.norm(corners[:, 0] - corners[:, 1], axis=1).mean())
    voxels = ATTACHMENT_VOXELS * voxel_mm / attachment_width
    grow = max(min(1.0, 0.85 * edge / attachment_width), voxels,
               float(np.sqrt(area / max_cells)) / cell)
    own = KERNEL_EDGES * edge
    kernel = (kernel_width if kernel_width > 0
              else max(own, min(KERNEL_VOXELS * voxel_mm, KERNEL_GROWTH * own)))
    return {"edge_mm": edge, "area_mm2": area, "kernel_width_mm": kernel,
            "attachment_width_mm": attachment_width * grow, "attachment_cell_mm": cell * grow,
            "at_voxel_scale": bool(voxels >= grow * (1 - 1e-6))}  # round-off of the voxel size


# contours are smoothed by at most this fraction of the finest attachment width: a small
# organ's attachment looks at the voxel scale, where voxel-scale smoothing removes its detail
SMOOTHING_PER_WIDTH = 0.3
# a frame whose mask volume is this many times (or 1 / this) the frame's before is named in a
# warning: breathing, filling and a heartbeat change an organ's volume far less per frame
VOLUME_JUMP = 2.0
# and a frame whose volume is this many times (or 1 / this) both its neighbours': an organ
# that swells or shrinks by a quarter goes on doing so for several frames, whereas one frame
# segmented wrongly (part of the organ cut off, a neighbour taken in) comes back at the next
VOLUME_SPIKE = 1.25


def contour_smoothing(spacing: np.ndarray, *, voxels: float,
                      attachment_width_mm: float) -> np.ndarray:
    """(3,) Gaussian sigma of the tracked contours in grid steps along each axis: ``voxels``
    steps (the staircase of a moving organ's mask differs from frame to frame; a contour that
    keeps it asks the flow to follow it), at most :data:`SMOOTHING_PER_WIDTH` of the finest
    attachment width in mm."""
    spacing = np.asarray(spacing, dtype=float)
    return np.minimum(voxels * spacing, SMOOTHING_PER_WIDTH * attachment_width_mm) / spacing


def contour_tolerance(spacing: np.ndarray) -> float:
    """Largest acceptable mean contour error of a frame, mm: half the mean voxel size."""
    return 0.5 * float(np.mean(spacing))


def leaves_contour(error_back: list[float] | np.ndarray, spacing: np.ndarray) -> list[int]:
    """The rows of ``error_back`` (T,) mm (:func:`contour_to_mesh`'s mean, the reference
    frame's first) where it exceeds the reference frame's by more than
    :func:`contour_tolerance`: there the mesh leaves part of the contour. Against the
    reference's because a coarse mesh's chords, and the thin parts it smooths over, keep the
    contour off the mesh by as much as a voxel at rest."""
    limit = contour_tolerance(spacing)
    return [i for i in range(1, len(error_back)) if error_back[i] - error_back[0] > limit]


def track_sequence(seq: Sequence, mesh: QuadMesh, frames: Iterable[int], *,
                   temporal_smoothing: str = "auto", **options) -> TrackState:
    """Track ``mesh`` (on frame ``frames[0]``) through ``frames`` of ``seq``: the
    registrations of :func:`track_frames` (same keyword parameters), one warning for each
    kind of frame that needs a look (:func:`warn_frames`), then the trajectories smoothed
    over time (``temporal_smoothing`` "auto"; "off": none; :func:`smoothed_over_time`)."""
    state = track_frames(seq, mesh, frames, **options).ordered()
    warn_frames(state, seq)
    return smoothed_over_time(state, mesh) if temporal_smoothing == "auto" else state


# a registration whose attachment ends below this (mm^2, the optimiser's floor: the round-off
# of an exact match) matched its frame exactly: the smoothing over time keeps it where it is
EXACT_ATTACHMENT = 1e-5


def smoothed_over_time(state: TrackState, mesh: QuadMesh) -> TrackState:
    """``state`` (ordered) with its trajectories smoothed over time
    (:func:`bladder4d.tracking.temporal.smooth_over_time`, on the frame numbers, so that a
    frame left out is a gap), the strength chosen by cross-validation and held down where
    it would move the vertices across the surface by more than the frames' mean contour
    error; the reference frame and every frame whose registration matched its contour
    exactly (a frame equal to the reference) held; a frame whose mask volume stands out from
    its neighbours' (:func:`volume_outliers`) is left out, as registered. Each frame's
    registration is kept in ``registered``, the strength and effective frames in
    ``temporal``, and the mean shift of each frame's vertices (mm) in
    ``diagnostics["temporal_shift"]``; ``diagnostics["inverted_quads"]`` counts the smoothed
    vertices' inverted quads of ``mesh`` (the reference's)."""
    registered = np.stack(state.trajectories)
    frames = np.asarray(state.frames)
    # a frame whose mask volume stands out from its neighbours' (a failed segmentation, which
    # warn_frames names) is left out, as it was registered: its error is not jitter to
    # spread over its neighbours
    volumes = state.diagnostics.get("mask_volume", [])
    used = (~volume_outliers(volumes) if len(volumes) == len(frames)
            else np.ones(len(frames), dtype=bool))
    held = np.asarray(state.diagnostics["attachment"])[used] < EXACT_ATTACHMENT
    held[0] = True
    # across the surface the contours place each frame's vertices to about their contour
    # error: a smoothing that moves them further takes motion away, not jitter
    contour_error = np.asarray(state.diagnostics["error"])[used]
    normals = np.stack([vertex_normals(v, mesh.faces) for v in registered[used]])
    result = smooth_over_time(registered[used], times=frames[used], held=held,
                              normals=normals,
                              across_limit_mm=float(contour_error[~held].mean())
                              if (~held).any() else 0.0)
    smoothed, shift = registered.copy(), np.zeros(len(frames))
    smoothed[used], shift[used] = result.trajectories, result.shift_mm
    out = state.only(state.frames + state.skipped)
    out.registered = list(registered)
    out.trajectories = list(smoothed)
    out.temporal = {"strength": result.strength, "effective_frames": result.dof}
    out.diagnostics["temporal_shift"] = [float(v) for v in shift]
    out.diagnostics["inverted_quads"] = [len(inverted_faces(mesh, v)) for v in smoothed]
    return out


class _FrameTargets:
    """How each frame becomes the registration's target, as the mesh's frame did: cleaned
    (:meth:`clean`) and contoured on every attachment level (:meth:`contour`)."""

    def __init__(self, seq: Sequence, mesh: QuadMesh, *, centre: np.ndarray, scales: dict,
                 levels: list[float], smoothing_mm: float, topology: str,
                 edge_length_mm: float, contour_step_voxels: int,
                 contour_smoothing_voxels: float, resample_ratio: float,
                 grid_weighting: float, torch_dtype: torch.dtype, device: str):
        self.seq, self.centre, self.smoothing_mm = seq, centre, smoothing_mm
        # on anisotropic voxels, the contours' elements weighted by how precisely the grid
        # places them (attachments.grid_weights); isotropic ones are all alike
        anisotropic = float(np.max(seq.spacing)) > float(np.min(seq.spacing)) * (1 + 1e-6)
        self.voxel_axes = (np.asarray(seq.affine, dtype=np.float64)[:3, :3]
                           if grid_weighting > 0 and anisotropic else None)
        self.weight_ratio = grid_weighting
        self.step, self.resample_ratio = contour_step_voxels, resample_ratio
        self.dtype, self.device = torch_dtype, device
        self.cells = [scales["attachment_cell_mm"] * f for f in levels]
        self.sigma = contour_smoothing(seq.spacing, voxels=contour_smoothing_voxels,
                                       attachment_width_mm=scales["attachment_width_mm"])
        self.thick = has_thick_slices(seq.spacing, resample_ratio)
        # the cleaned frame's surface serves as its contour unless the contour differs from it
        self.own_contour = (contour_step_voxels != 1
                            or bool(np.any(self.sigma > smoothing_mm / seq.spacing)))
        # the frames get the topology of the mesh: genus 0 when the mesh was made a sphere
        self.topology = ("sphere" if topology != "keep" and mesh.euler_characteristic == 2
                         else topology)
        self.options = {"smoothing_mm": smoothing_mm, "vertices": len(mesh.vertices),
                        "edge_length_mm": edge_length_mm}
        self.first_repair: tuple[str, float] | None = None  # the reference frame's repair

    def clean(self, t: int) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray] | None, int]:
        """Frame ``t`` cleaned as the mesh was made (one component). The reference frame (the
        first cleaned) is repaired as the mesh was; every later frame gets its repair, needed
        or not, so that all targets are processed alike, and no other: a handle that a later
        frame alone has is left as it is. The attachment does not need genus 0, and a
        further repair moves the target more than the handle does: an opening cuts thin
        parts of the organ away, and the closing that fills a handle between two thick
        slices can reach mm from the surface (measured on real organs under known motion;
        docs/choices.md). Returns (solid, the smoothed surface judged for the reference
        frame's repair or None, voxels changed)."""
        name = f"{self.seq.name} frame {t}"
        if self.first_repair is not None:
            solid, changed = repaired_as(self.seq.frame(t), self.seq.affine, self.first_repair,
                                         name=name)
            return solid, None, changed
        options = {**self.options, "name": name}
        try:
            solid, surface, record = organ_surface(self.seq.frame(t), self.seq.affine,
                                                   topology=self.topology, **options)
        except BadInput:  # a frame that cannot be made genus 0: the attachment does not need it
            solid, surface, record = organ_surface(self.seq.frame(t), self.seq.affine,
                                                   topology="auto", **options)
        self.first_repair = (record["operation"], record["radius_mm"])
        return solid, surface, record["voxels_changed"]

    def contour(self, solid: np.ndarray,
                surface: tuple[np.ndarray, np.ndarray] | None) -> list:
        """A cleaned frame's targets, one per attachment level (centred mm); ``surface``: its
        smoothed surface where :meth:`clean` made it."""
        seq = self.seq
        if self.thick:
            fine, fine_affine = finer_grid(solid, seq.affine, max_ratio=self.resample_ratio)
            fine_sigma = self.sigma * seq.spacing / voxel_sizes(fine_affine)
            verts, tris = solid_surface(fine, fine_affine, self.smoothing_mm, self.step,
                                        fine_sigma)
        else:
            verts, tris = (solid_surface(solid, seq.affine, self.smoothing_mm, self.step,
                                         self.sigma) if self.own_contour or surface is None
                           else surface)
        return Target.levels_from_surface(verts - self.centre, tris, self.dtype, self.device,
                                          self.cells, voxel_axes_mm=self.voxel_axes,
                                          max_ratio=self.weight_ratio)


# contour points at most, of a frame's raw contour, whose distance to the tracked mesh is
# measured (a fixed stride through them: a 289 mL sphere's contour on 1 mm voxels has
# 32,000; these take 4-5 ms)
BACK_POINTS = 1000


def contour_to_mesh(contour: TriangleSurface, vertices: np.ndarray,
                    faces: np.ndarray) -> np.ndarray:
    """Distances (mm) from points of the raw ``contour`` (at most :data:`BACK_POINTS`, evenly
    through its vertices) to the quad mesh (``vertices`` (N, 3) mm, ``faces`` (F, 4)): the
    contour error the other way, which is large where the mesh does not reach part of the
    contour (a mesh folded up on part of it lies on the contour, close by the vertices'
    own distances)."""
    stride = max(1, -(-len(contour.vertices) // BACK_POINTS))
    mesh = TriangleSurface(vertices, quads_to_triangles(faces))
    return mesh.distance(contour.vertices[::stride])


def frame_figures(dist: np.ndarray, back: np.ndarray, solid: np.ndarray, repair: int,
                  spacing: np.ndarray) -> dict[str, float]:
    """A frame's diagnostics of its contour and mask: the vertices' distances to the raw
    contour ``dist`` (mm), the contour's distances to the mesh ``back`` (mm,
    :func:`contour_to_mesh`), the repair's voxels, the mask's volume (mm^3, voxels of
    ``spacing`` mm) and its voxels on the image border."""
    return {"error": dist.mean(), "error_max": dist.max(),
            "error_p95": np.percentile(dist, 95), "error_back": back.mean(),
            "repair_voxels": repair,
            "mask_volume": solid.sum() * float(np.prod(spacing)),
            "border_voxels": border_voxels(solid)}


def track_frames(
    seq: Sequence,
    mesh: QuadMesh,
    frames: Iterable[int],
    *,
    kernel_width_mm: float = 0.0,
    time_points: int = 2,
    method: str = "midpoint",
    attachment: str = "varifold",
    attachment_width_mm: float = 4.0,
    coarse_to_fine: int = 2,
    attachment_cell_mm: float = 3.0,
    attachment_max_cells: int = 1500,
    affine_start: bool = True,
    affine_regularity: float = 0.1,
    affine_robust: bool = True,
    unseen_rotation: float = 0.075,
    regularity: float = 3e-2,
    controls: str = "vertices",
    max_controls: int = 150,
    control_spacing_mm: float = 8.0,
    mode: str = "anchored",
    contour_step_voxels: int = 1,
    contour_smoothing_voxels: float = 0.75,
    resample_ratio: float = 2.0,
    grid_weighting: float = 2.5,
    max_iterations: int = 10,
    tolerance: float = 1e-3,
    dtype: str = "float32",
    smoothing_mm: float = 0.5,
    topology: str = "auto",
    edge_length_mm: float = 0.0,
    segment_frames: int = 10,
    state: TrackState | None = None,
    on_frame: Callable[[TrackState], None] | None = None,
    device: str = "cpu",
) -> TrackState:
    """Register ``mesh`` (on frame ``frames[0]``) onto every other frame of ``frames``.

    The reference frame's smoothed marching-cubes contour is registered onto every frame's
    contour, built the same way (``mode="anchored"``, warm-started from the previous frame's
    affine and momenta within a segment, when they fit better than the identity), or frame
    t-1's contour onto frame t's (``"sequential"``, the paper); mesh vertices spread over the
    surface (or a grid of ``control_spacing_mm``, ``controls="grid"``) are the control points
    and all vertices ride on the flow.

    Parameters (defaults: the packaged ``[track]`` values, docs/choices.md for why)
    ----------
    kernel_width_mm : Gaussian deformation kernel sigma; 0 = 3.5 mean mesh edges, raised on
        thick slices towards 4 voxels by at most 1.5x (:func:`tracking_scales`).
    time_points, method : the shooting's fixed time grid and torchdiffeq solver.
    attachment, attachment_width_mm, coarse_to_fine, attachment_cell_mm,
    attachment_max_cells : the data term (varifold | pointcloud | chamfer), its finest
        width, the number of levels (widths x 2 per coarser level), the cell size the
        contours are summed over, and the cell count above which width and cell grow
        (:func:`tracking_scales`).
    affine_start, affine_regularity, affine_robust : fit an affine first, with this prior
        weight, and refit it robustly (:func:`bladder4d.tracking.register.robust_affine`).
    unseen_rotation : rotations that move the reference contour across itself less than this
        times a shift of the same arc (a round organ about its own axis) are held at none
        (:func:`bladder4d.tracking.register.unseen_rotations`; 0: every rotation fitted).
    regularity : weight of the deformation energy.
    controls, max_controls, control_spacing_mm : where the momenta live: the mesh vertices,
        at most ``max_controls`` of them spread over the surface
        (:func:`bladder4d.tracking.register.spread_vertices`), or a grid of
        ``control_spacing_mm`` (``"grid"``).
    contour_step_voxels, contour_smoothing_voxels : marching-cubes step of the contours, and
        the Gaussian sigma they are smoothed with, in grid steps along each axis (at least
        ``smoothing_mm``; :func:`contour_smoothing`).
    resample_ratio : thick slices: where an axis's voxels are longer than this times the
        smallest voxel size, the contours are drawn on a finer grid whose surface between
        slices is interpolated (:func:`bladder4d.mesh.surface.finer_grid`), not a staircase
        that stays with the grid while the organ moves (0: on the image's grid). The contour
        step then counts steps of the finer grid; the smoothing stays in image voxels.
    grid_weighting : on anisotropic voxels, each contour element counts in the varifold by
        how precisely the image's grid places it along its normal (a surface facing along
        thick slices is known to a slice, one facing across them to a pixel;
        :func:`bladder4d.tracking.attachments.grid_weights`), the voxel sides counted up to
        this many times the smallest (0: every element alike).
    max_iterations, tolerance : per stage and level; relative loss decrease over 5 steps.
    dtype : float32 | float64.
    smoothing_mm, topology, edge_length_mm : how each frame is cleaned, as the mesh was
        (:func:`bladder4d.mesh.topology.organ_surface`).
    segment_frames : anchored mode: the frames after the reference are cut into segments of
        this many (0: one), each started from the identity and warm-started within, so that
        segments can run in parallel with the results of one process (:func:`segment_jobs`).
    state : a checkpoint to continue: its frames are skipped, a frame after them is
        warm-started from theirs. on_frame : called after each frame (checkpointing,
        progress). device : torch device.

    Returns the state with (T, N, 3) world-mm trajectories.
    """
    torch_dtype = torch.float64 if dtype == "float64" else torch.float32
    centre = mesh.vertices.mean(0)  # registration runs in centred coordinates (float32 safety)
    state = state or TrackState()
    done = set(state.frames)
    scales = tracking_scales(mesh, kernel_width=kernel_width_mm,
                             attachment_width=attachment_width_mm, cell=attachment_cell_mm,
                             max_cells=attachment_max_cells,
                             voxel_mm=float(np.max(seq.spacing)))
    state.scales = {key: float(scales[key]) for key in
                    ("kernel_width_mm", "attachment_width_mm", "attachment_cell_mm")}
    levels = [2.0**k for k in reversed(range(coarse_to_fine))]
    widths = [scales["attachment_width_mm"] * f for f in levels]
    options = {"kernel_width_mm": scales["kernel_width_mm"], "regularity": regularity,
               "time_points": time_points, "method": method, "attachment": attachment,
               "attachment_widths_mm": widths, "affine_start": affine_start,
               "affine_regularity": affine_regularity, "affine_robust": affine_robust,
               "unseen_rotation": unseen_rotation,
               # where the finest attachment looks at the voxel scale (a small organ on thick
               # slices), its fit follows the slices' staircase: a warm start goes through
               # the coarse level first, as a fresh one does (docs/choices.md)
               "refine_warm_start": not scales["at_voxel_scale"],
               "max_iterations": max_iterations, "tolerance": tolerance}

    prepare = _FrameTargets(seq, mesh, centre=centre, scales=scales, levels=levels,
                            smoothing_mm=smoothing_mm, topology=topology,
                            edge_length_mm=edge_length_mm,
                            contour_step_voxels=contour_step_voxels,
                            contour_smoothing_voxels=contour_smoothing_voxels,
                            resample_ratio=resample_ratio, grid_weighting=grid_weighting,
                            torch_dtype=torch_dtype, device=device)
    clean, contour = prepare.clean, prepare.contour
    as_t = lambda a: torch.as_tensor(a, dtype=torch_dtype, device=device)  # noqa: E731

    # the vertices that carry the momenta: all of a mesh of up to max_controls (the paper's
    # flow), else that many spread over it. A registration's cost grows with the square of
    # the control points, and neighbours far closer than a kernel width (3.5 edges) add
    # unknowns, not detail: the default 150 of a 342-vertex mesh lie about 1.5 edges apart
    # (docs/choices.md)
    state.control_vertices = (spread_vertices(mesh.vertices, max_controls)
                              if controls == "vertices" else None)
    chosen = state.control_vertices if len(mesh.vertices) > max_controls else None

    def control_points(start):
        if controls == "grid":
            return as_t(grid_control_points(start - centre, control_spacing_mm,
                                            scales["kernel_width_mm"] / 2))
        return as_t((start if chosen is None else start[chosen]) - centre)

    frames = list(frames)
    anchored = mode == "anchored"
    # anchored frames start afresh at each segment's first frame, sequential ones at every one
    starts = ({job[1] for job in segment_jobs(frames, segment_frames)} if anchored
              else set(frames[1:]))
    reference, reference_frame = None, None  # the contour registered, and its frame
    if state.frames and any(t not in done for t in frames):
        # resumed: the first frame is cleaned first, as in an uninterrupted run, so that the
        # later frames get its repair
        reference, reference_frame = contour(*clean(state.frames[0])[:2]), state.frames[0]
    for i, t in enumerate(frames):
        if t in done:
            continue
        started = time.perf_counter()
        # one cleaning of the frame serves both surfaces: the raw one (the contour error) and
        # the smoothed target
        try:
            solid, surface, repair = clean(t)
        except EmptyFrame:
            if not state.frames:  # the reference frame: nothing to track from
                raise
            # a segmentation that failed on one frame: left out (and named in a warning),
            # not a reason to lose the frames after it
            state.skip(t)
            if on_frame:
                on_frame(state)
            continue
        raw = TriangleSurface(*solid_surface(solid, seq.affine))
        if not state.frames:
            dist = raw.distance(mesh.vertices)
            if dist.mean() > 2 * seq.spacing.max():
                raise BadInput(f"mesh does not lie on frame {t}'s surface (mean distance "
                               f"{dist.mean():.2f} mm): made from another sequence?")
            reference, reference_frame = contour(solid, surface), t
            state.add(t, mesh.vertices.copy(), np.eye(4),
                      np.zeros((len(control_points(mesh.vertices)), 3)), loss=0.0,
                      attachment=0.0, iterations=0, seconds=time.perf_counter() - started,
                      retries=0, inverted_quads=0,
                      **frame_figures(dist, contour_to_mesh(raw, mesh.vertices, mesh.faces),
                                      solid, repair, seq.spacing))
            if on_frame:
                on_frame(state)
            continue
        # the frame before, or where it was left out, the last one tracked before it
        tracked = set(state.frames)
        before = next(f for f in reversed(frames[:i]) if f in tracked)
        previous = state.frames.index(before)
        wanted = frames[0] if anchored else before
        if reference_frame != wanted:  # sequential, resumed
            reference, reference_frame = contour(*clean(wanted)[:2]), wanted
        start = mesh.vertices if anchored else state.trajectories[previous]
        vertices_t = as_t(start - centre)
        controls_t = control_points(start)
        # warm-started from the frame just before only (after a frame left out, afresh: as a
        # worker, which has only its own segment's frames, would)
        warm = (t not in starts and before == frames[i - 1]
                and len(state.momenta[previous]) == len(controls_t))
        try:
            result = register(
                reference, target := contour(solid, surface), controls=controls_t,
                points=None if controls == "vertices" and chosen is None else vertices_t,
                momenta=as_t(state.momenta[previous]) if warm else None,
                affine=as_t(_shifted(state.affines[previous], -centre)) if warm else None,
                **options)
        except RunFailed as exc:
            raise RunFailed(f"{seq.name}: frame {t}: {exc}") from None
        vertices = result.points.double().cpu().numpy() + centre
        if not np.isfinite(vertices).all():
            raise RunFailed(f"{seq.name}: frame {t}: non-finite vertices")
        dist = raw.distance(vertices)
        inverted = inverted_faces(mesh, vertices)
        if len(inverted):
            log.warning("frame %d: %d inverted quads", t, len(inverted))
        state.add(t, vertices, _shifted(result.affine.double().cpu().numpy(), centre),
                  result.momenta.double().cpu().numpy(), loss=result.loss,
                  attachment=result.attachment, iterations=result.iterations,
                  seconds=time.perf_counter() - started, retries=result.retries,
                  inverted_quads=len(inverted),
                  **frame_figures(dist, contour_to_mesh(raw, vertices, mesh.faces), solid,
                                  repair, seq.spacing))
        if not anchored:
            reference, reference_frame = target, t
        if on_frame:
            on_frame(state)
    return state


def volume_jumps(frames: list[int], volumes: list[float], *, factor: float = VOLUME_JUMP,
                 spike: float = VOLUME_SPIKE) -> list[int]:
    """The frames (of ``frames``, in order) whose mask volume is more than ``factor`` times, or
    less than 1 / ``factor`` times, the frame's before, or more than ``spike`` times (less than
    1 / ``spike`` times) both the frame's before and the frame's after: an organ does not do
    that between frames, a failed segmentation does (the organ missing or cut, a speck left,
    a neighbour taken in for one frame)."""
    v = np.log(np.maximum(np.asarray(volumes, dtype=np.float64), 1e-12))
    step = np.diff(v)  # log of each frame's volume against the frame's before
    jump = np.abs(step) > np.log(factor)
    # frame k (0 < k < n - 1) is a spike when it stands out from both neighbours the same way
    rise, fall = step[:-1], -step[1:]
    peak = np.minimum(rise, fall) > np.log(spike)
    dip = np.maximum(rise, fall) < -np.log(spike)
    named = np.zeros(len(v), dtype=bool)
    named[1:] |= jump
    named[1:-1] |= peak | dip
    return [int(t) for t, n in zip(frames, named, strict=True) if n]


def volume_outliers(volumes: list[float], *, window: int = 5,
                    spike: float = VOLUME_SPIKE) -> np.ndarray:
    """(T,) bool: the frames whose mask volume is more than ``spike`` times, or less than
    1 / ``spike`` times, the median volume of the ``window`` frames around it (a frame
    segmented wrongly, not the frame after it, which :func:`volume_jumps` names too); never
    the first."""
    v = np.asarray(volumes, dtype=np.float64)
    half = window // 2
    padded = np.pad(v, half, mode="edge")
    median = np.median(np.lib.stride_tricks.sliding_window_view(padded, window), axis=1)
    ratio = v / np.maximum(median, 1e-12)
    out = (ratio > spike) | (ratio < 1 / spike)
    out[:1] = False
    return out


def warn_frames(state: TrackState, seq: Sequence) -> None:
    """One warning line naming the frames left out (their mask empty), one for the frames whose
    topology was repaired, one naming the frames whose mean contour error is above
    :func:`contour_tolerance`, one naming the frames whose contour lies further from the
    mesh than the reference frame's by more than that (:func:`contour_to_mesh`: a mesh
    folded up on part of the contour has a small contour error), one naming the frames where
    the organ reaches the image border (cut by the field of view), one when the organ is
    small for its voxels (:func:`voxels_across` of the reference frame under
    :data:`SMALL_ORGAN_VOXELS`), and one naming the frames whose mask volume jumps
    (:func:`volume_jumps`): the mesh follows the masks, so a frame segmented wrongly is
    tracked wrongly with a small contour error. ``state`` ordered."""
    if state.skipped:
        log.warning("%s: %d empty frame(s) left out (no voxel inside the mask): %s: check their "
                    "segmentation", seq.name, len(state.skipped), listed(sorted(state.skipped)))
    repaired = sum(1 for v in state.diagnostics.get("repair_voxels", []) if v)
    if repaired:
        log.warning("%s: topology repaired below the mesh's resolution on %d frame(s), as for "
                    "the mesh", seq.name, repaired)
    limit = contour_tolerance(seq.spacing)
    far = sorted(f for f, e in zip(state.frames, state.diagnostics["error"], strict=True)
                 if e > limit)
    if far:
        log.warning("%s: %d frame(s) with a mean contour error above %.2f mm (half a voxel): "
                    "%s", seq.name, len(far), limit, listed(far))
    back = state.diagnostics.get("error_back", [])
    if len(back) == len(state.frames):  # an older checkpoint lacks them
        short = [state.frames[i] for i in leaves_contour(back, seq.spacing)]
        if short:
            log.warning("%s: %d frame(s) where the mesh leaves part of the contour (the "
                        "contour's mean distance to the mesh more than %.2f mm above frame "
                        "%d's): %s: a motion beyond the registration's reach, or a failed "
                        "segmentation", seq.name, len(short), limit, state.frames[0],
                        listed(short))
    border = state.diagnostics.get("border_voxels", [])
    cut = ([f for f, n in zip(state.frames, border, strict=True) if n]
           if len(border) == len(state.frames) else [])  # an older checkpoint lacks them
    if cut:
        log.warning("%s: the organ reaches the image border on %d frame(s): %s: cut by the "
                    "field of view, the mesh follows the border there", seq.name, len(cut),
                    listed(cut))
    volumes = state.diagnostics.get("mask_volume", [])
    if volumes and len(volumes) == len(state.frames):  # an older checkpoint lacks them
        across = voxels_across(volumes[0], seq.spacing)
        if across < SMALL_ORGAN_VOXELS:
            log.warning("%s: the organ is small for its voxels (a ball of its volume: %.1f "
                        "voxels of %.1f mm in radius; under %g, tracking was measured up to "
                        "1.2 mm off on known motions, docs/accuracy.md): check it on this "
                        "anatomy with `bladder4d phantom --from`, `run --truth` and `score`",
                        seq.name, across, float(np.max(seq.spacing)), SMALL_ORGAN_VOXELS)
        jumps = volume_jumps(state.frames, volumes)
        if jumps:
            log.warning("%s: the mask's volume changes more than %gx from the frame before, or "
                        "more than %gx from both neighbours, at frame(s) %s: check their "
                        "segmentation (the mesh follows the masks)", seq.name, VOLUME_JUMP,
                        VOLUME_SPIKE, listed(jumps))


def listed(items: list, most: int = 10) -> str:
    """Frame numbers (or their labels) for a warning or a report line: the first ``most``,
    comma-separated, then "..."."""
    return ", ".join(map(str, items[:most])) + (" ..." if len(items) > most else "")


def segment_jobs(frames: Iterable[int], segment_frames: int) -> list[list[int]]:
    """The anchored tracking's independent jobs: ``[reference, *segment]`` for each segment of
    :func:`track_frames` (``segment_frames`` each, 0: one)."""
    frames = list(frames)
    length = segment_frames if segment_frames > 0 else max(len(frames) - 1, 1)
    rest = frames[1:]
    return [[frames[0], *rest[k:k + length]] for k in range(0, len(rest), length)]
