"""A mask in, the organ's regular pure-quad mesh out: cleaning, topology repair, marching
cubes, Instant Meshes and relaxation, with the mesh's quality record."""

from __future__ import annotations

import logging

import numpy as np

from bladder4d.errors import BadInput
from bladder4d.io.nifti import voxel_sizes
from bladder4d.mesh.quadmesh import QuadMesh
from bladder4d.mesh.remesh import CANDIDATES, quad_remesh, vertex_goal
from bladder4d.mesh.surface import border_voxels, solid_surface
from bladder4d.mesh.topology import describe_repair, organ_surface

log = logging.getLogger("bladder4d")

# handles too large to close are kept and meshed at other vertex counts only up to this many
# (a gut's loop); a quad mesh of a few hundred vertices does not carry a dozen
MAX_KEPT_HANDLES = 2
# a closed quad mesh of V vertices and genus g has a mean valence of 4 + 8 (g - 1) / V: beyond
# g = V / 16 that is above 4.5, which no regular quad remeshing gives, so that many handles
# larger than an edge are refused at once rather than searched for (a skeleton, a vessel tree)
VERTICES_PER_HANDLE = 16
# Instant Meshes runs on a marching-cubes surface coarse enough for about this many triangles
# per vertex asked (input edges ~4x shorter than the mesh's): its cost follows the input's size
GUIDE_TRIANGLES_PER_VERTEX = 40
# a part of the organ farther than this many mean edges from the mesh is named in a warning:
# the mesh cuts it off (a tail or lobe thinner than an edge)
CUT_OFF_EDGES = 2.0
# edges shorter than this share of the finest voxel side are named in a warning: the mask
# holds no detail finer than its voxels, and the cost of tracking grows with the vertex count
FINE_EDGE_VOXELS = 0.5


def guide_step(triangles: int, vertices: int) -> int:
    """The marching-cubes step (voxels) of the surface that Instant Meshes runs on: the
    largest whose triangles, about ``triangles`` / step^2, still number
    :data:`GUIDE_TRIANGLES_PER_VERTEX` per vertex of the ``vertices`` asked (1: full)."""
    return max(1, int(np.sqrt(triangles / (GUIDE_TRIANGLES_PER_VERTEX * max(vertices, 1)))))


def mesh_mask(
    mask: np.ndarray,
    affine: np.ndarray,
    *,
    vertices: int = 342,
    edge_length_mm: float = 0.0,
    smoothing_mm: float = 0.5,
    topology: str = "auto",
    relax_iterations: int = 10,
    extractions: int = CANDIDATES,
    name: str = "mask",
) -> tuple[QuadMesh, dict]:
    """The closed, outward, pure-quad mesh (world mm) of the organ in a boolean ``mask``
    (X, Y, Z) with its (4, 4) voxel -> world mm ``affine``.

    Parameters
    ----------
    vertices : target vertex count (+-20 %), unless ``edge_length_mm`` > 0 sets the edge.
    smoothing_mm : Gaussian smoothing of the mask before marching cubes (0 = none).
    topology : ``auto`` (handles smaller than about one edge are closed or cut, larger ones
        kept), ``sphere`` (genus 0) or ``keep`` (the mask's own topology, or an error).
    relax_iterations : tangential relaxation sweeps, the vertices kept on the surface.
    extractions : valid Instant Meshes extractions compared; the one closest to the surface
        is kept (:func:`bladder4d.mesh.remesh.quad_remesh`'s ``candidates``).
    name : how messages name the mask.

    Returns
    -------
    (mesh, record): the record holds the mesh quality (vertices, quads, valences, distance
    to the unsmoothed marching-cubes surface in mm, seconds), the voxel size, the organ's
    voxels on the image border (``border_voxels``: cut by the field of view) and the
    topology repair (``topology_repair``: voxels changed, Euler characteristic before and
    after, largest change in mm). Raises BadInput when no valid mesh can be made.
    """
    options = {"smoothing_mm": smoothing_mm, "vertices": vertices,
               "edge_length_mm": edge_length_mm, "name": name}
    solid, (verts, tris), repair = organ_surface(mask, affine, topology=topology, **options)

    def remesh(solid, verts, tris, other_goals=True):
        asked = vertex_goal(verts, tris, vertices=vertices, edge_length=edge_length_mm,
                            name=name)
        step = guide_step(len(tris), asked)
        guide = solid_surface(solid, affine, smoothing_mm, step) if step > 1 else None
        # measured against the raw marching-cubes surface of the solid, not the smoothed one
        raw = solid_surface(solid, affine) if smoothing_mm > 0 else None
        return quad_remesh(verts, tris, vertices=vertices, edge_length=edge_length_mm,
                           relax_iterations=relax_iterations, name=name,
                           candidates=extractions,
                           other_goals=other_goals, guide=guide, measured_on=raw)

    # an edge too short for any mesh is refused here, not taken for a failed extraction
    goal = vertex_goal(verts, tris, vertices=vertices, edge_length=edge_length_mm, name=name)
    # handles kept by `auto` that no quad mesh carries: genus 0 before other vertex goals
    handles = topology == "auto" and repair["euler_after"] < 2
    kept = (2 - repair["euler_after"]) // 2
    if handles and kept > goal / VERTICES_PER_HANDLE:
        raise BadInput(f"{name}: {kept} handles larger than the mesh's edges remain after "
                       f"closing and opening the smaller ones (Euler characteristic "
                       f"{repair['euler_after']}): not one organ's closed surface (a "
                       f"skeleton, vessels?); a quad mesh of ~{goal} vertices carries at most "
                       f"{int(goal / VERTICES_PER_HANDLE)}. Segment one organ, or set "
                       "mesh.topology = \"sphere\" to close them by larger closings")
    try:
        mesh, record = remesh(solid, verts, tris, other_goals=not handles)
    except BadInput:
        if not handles:
            raise
        log.warning("%s: no quad mesh carries this surface's %d handle(s) at this vertex "
                    "count; making it a sphere topologically", name,
                    (2 - repair["euler_after"]) // 2)
        try:
            sphere = organ_surface(mask, affine, topology="sphere", **options)
            mesh, record = remesh(sphere[0], *sphere[1])
            solid, (verts, tris), repair = sphere
        except BadInput:  # handles too large to close: keep a few, other vertex counts
            if repair["euler_after"] < 2 - 2 * MAX_KEPT_HANDLES:
                raise
            log.warning("%s: the handles are too large to remove; trying other vertex "
                        "counts with them", name)
            mesh, record = remesh(solid, verts, tris)
    if repair["voxels_changed"]:
        log.warning("%s: %s", name, describe_repair(repair))
    record["border_voxels"] = border_voxels(solid)
    if record["border_voxels"]:
        log.warning("%s: the organ reaches the image border (%d voxels): cut by the field of "
                    "view, its surface there is the border's", name, record["border_voxels"])
    if record["surface_to_mesh_max_mm"] > CUT_OFF_EDGES * record["mean_edge_mm"]:
        log.warning("%s: parts of the organ lie up to %.0f mm from the mesh (95 %% within "
                    "%.1f mm): thinner than its %.1f mm edges; more vertices follow them",
                    name, record["surface_to_mesh_max_mm"], record["surface_to_mesh_p95_mm"],
                    record["mean_edge_mm"])
    record["voxel_size_mm"] = [float(s) for s in voxel_sizes(affine)]
    finest = min(record["voxel_size_mm"])
    if record["mean_edge_mm"] < FINE_EDGE_VOXELS * finest:
        log.warning("%s: the mesh's %.2f mm edges are under half its %.2g mm voxels, finer "
                    "than any detail the mask holds; tracking time grows with its %d vertices "
                    "(--vertices or --edge-length set fewer)", name, record["mean_edge_mm"],
                    finest, len(mesh.vertices))
    record["topology_repair"] = repair
    return mesh, record
