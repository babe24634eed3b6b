"""Regular pure-quad remeshing with Instant Meshes, then cleanup, relaxation and checks."""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import time

import numpy as np

from bladder4d.config import MAX_VERTICES
from bladder4d.errors import BadInput
from bladder4d.geometry import (
    TriangleSurface,
    euler_characteristic,
    quads_to_triangles,
    surface_area,
)
from bladder4d.mesh.quadmesh import QuadMesh, vertex_normals

log = logging.getLogger("bladder4d")


@contextlib.contextmanager
def _quiet_c_stdout():
    """Instant Meshes prints on C-level stdout: send file descriptor 1 to stderr meanwhile,
    so that our stdout stays clean for --json pipelines."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 1)
            yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def instant_meshes(verts: np.ndarray, tris: np.ndarray, request: int) -> QuadMesh:
    """One deterministic Instant Meshes run; ``request`` is its own vertex-count goal (the
    final pure-quad subdivision roughly quadruples it). Crease detection is off: an organ has
    no sharp features, and on a voxel staircase every vertex would be a crease (thousands of
    orientation singularities and holes in the extraction)."""
    import pynanoinstantmeshes as pim

    centre = verts.mean(axis=0)
    with _quiet_c_stdout():
        v, f = pim.remesh(np.ascontiguousarray(verts - centre, dtype=np.float32),
                          np.ascontiguousarray(tris, dtype=np.uint32),
                          int(request), deterministic=True, creaseAngle=-1.0)
    return QuadMesh(np.asarray(v, dtype=np.float64) + centre, np.asarray(f, dtype=np.int64))


def remove_degenerate(mesh: QuadMesh) -> QuadMesh:
    """Drop quads with a repeated corner and merge the two quads at each valence-2 vertex
    into one quad (a valence-2 vertex v in (v,a,x,b) and (v,b,y,a) -> quad (a,x,b,y))."""
    faces = mesh.faces
    faces = faces[np.array([len(set(f)) == 4 for f in faces.tolist()], dtype=bool)]
    for _ in range(len(faces)):
        val = QuadMesh(mesh.vertices, faces).valence
        bad = np.nonzero(val == 2)[0]
        if len(bad) == 0:
            break
        v = bad[0]
        rows = np.nonzero((faces == v).any(axis=1))[0]
        if len(rows) != 2:
            break
        quads = [np.roll(faces[r], -int(np.nonzero(faces[r] == v)[0][0])) for r in rows]
        (_, a, x, b), (_, b2, y, a2) = quads
        if a2 != a or b2 != b:
            break
        faces = np.vstack([np.delete(faces, rows, axis=0), [[a, x, b, y]]])
    used = np.unique(faces)
    remap = np.full(len(mesh.vertices), -1)
    remap[used] = np.arange(len(used))
    return QuadMesh(mesh.vertices[used], remap[faces])


def relax_on_surface(mesh: QuadMesh, surface: TriangleSurface, iterations: int) -> QuadMesh:
    """Tangential Laplacian relaxation, each sweep projected back onto ``surface``."""
    verts = mesh.vertices.copy()
    edges = mesh.edges
    degree = np.bincount(edges.ravel(), minlength=len(verts))[:, None]
    for _ in range(iterations):
        mean = np.zeros_like(verts)
        np.add.at(mean, edges[:, 0], verts[edges[:, 1]])
        np.add.at(mean, edges[:, 1], verts[edges[:, 0]])
        step = mean / degree - verts
        n = vertex_normals(verts, mesh.faces)
        step -= (step * n).sum(1, keepdims=True) * n
        verts, _ = surface.closest(verts + 0.5 * step)
    if iterations == 0:
        verts, _ = surface.closest(verts)
    return mesh.with_vertices(verts)


COVERAGE_POINTS = 5_000  # surface vertices (a fixed random subset) measured from the mesh
# valid extractions compared by how closely they follow the organ (Instant Meshes' result
# changes with a goal one vertex away, or a 1e-6 mm change of the surface)
CANDIDATES = 3


def quality(mesh: QuadMesh, surface: TriangleSurface) -> dict:
    """Counts, topology and shape figures of a quad mesh (distances in mm, angles in degrees).

    Distances both ways: ``surface_distance_*`` of the mesh's vertices from the organ's
    surface (how closely the mesh lies on it), and ``surface_to_mesh_*`` of the surface from
    the mesh (how much of the organ it follows: the flat quads' sagitta everywhere, and parts
    thinner than an edge, a lobe or a tail, that it cuts off)."""
    v = mesh.vertices[mesh.faces]  # (F, 4, 3)
    angles = []
    for k in range(4):
        e1 = v[:, (k + 1) % 4] - v[:, k]
        e2 = v[:, k - 1] - v[:, k]
        cos = (e1 * e2).sum(-1) / (np.linalg.norm(e1, axis=-1) * np.linalg.norm(e2, axis=-1))
        angles.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    lengths = np.linalg.norm(v - np.roll(v, -1, axis=1), axis=-1)
    dist = surface.distance(mesh.vertices)
    points = surface.vertices
    if len(points) > COVERAGE_POINTS:
        points = points[np.random.default_rng(0).choice(len(points), COVERAGE_POINTS,
                                                        replace=False)]
    # the mesh's triangles are large: more candidates than for the fine surface's queries
    coverage = TriangleSurface(mesh.vertices, quads_to_triangles(mesh.faces), k=16
                               ).distance(points)
    hist = np.bincount(mesh.valence)
    return {
        "vertices": int(len(mesh.vertices)),
        "quads": int(len(mesh.faces)),
        "euler_characteristic": int(mesh.euler_characteristic),
        "closed_manifold": bool(mesh.is_closed_manifold),
        "signed_volume_mm3": float(mesh.signed_volume),
        "valence_histogram": {str(k): int(c) for k, c in enumerate(hist) if c},
        "irregular_vertices": int((mesh.valence != 4).sum()),
        "mean_edge_mm": float(lengths.mean()),
        "surface_distance_mean_mm": float(dist.mean()),
        "surface_distance_max_mm": float(dist.max()),
        "surface_to_mesh_mean_mm": float(coverage.mean()),
        "surface_to_mesh_p95_mm": float(np.percentile(coverage, 95)),
        "surface_to_mesh_max_mm": float(coverage.max()),
        "min_quad_angle_deg": float(np.min(angles)),
        "max_aspect_ratio": float((lengths.max(1) / np.maximum(lengths.min(1), 1e-12)).max()),
    }


def vertex_goal(verts: np.ndarray, tris: np.ndarray, *, vertices: int, edge_length: float,
                name: str = "surface") -> int:
    """The vertex count a remesh of the surface aims for: ``vertices``, or where
    ``edge_length`` (mm) > 0, the surface's area over its square (at least 8). Raises
    BadInput when that edge asks for more than :data:`MAX_VERTICES`."""
    if edge_length <= 0:
        return vertices
    area = surface_area(verts, tris)
    goal = max(8, int(round(area / edge_length**2)))
    if goal > MAX_VERTICES:
        raise BadInput(f"{name}: an edge of {edge_length:g} mm asks for about {goal:,} "
                       f"vertices on this {area:,.0f} mm^2 surface; the most is "
                       f"{MAX_VERTICES:,}: give a longer edge")
    return goal


def quad_remesh(
    verts: np.ndarray,
    tris: np.ndarray,
    *,
    vertices: int = 342,
    edge_length: float = 0.0,
    relax_iterations: int = 10,
    name: str = "surface",
    other_goals: bool = True,
    guide: tuple[np.ndarray, np.ndarray] | None = None,
    measured_on: tuple[np.ndarray, np.ndarray] | None = None,
    candidates: int = CANDIDATES,
) -> tuple[QuadMesh, dict]:
    """Pure-quad, closed, outward mesh of a closed triangle surface (world mm).

    The target is ``vertices`` (± 20 %) or, when ``edge_length`` > 0, a mean edge of that many mm.
    ``guide``: a coarser triangulation (vertices, triangles) of the same surface on which
    Instant Meshes runs (its cost grows with the input's size, and a few hundred quads need
    no 100,000 triangles); the mesh is still relaxed onto and measured against the full
    surface, and when no extraction from the guide is valid, at the count asked and (with
    ``other_goals``) at the larger goals, the full surface is tried the same way: the larger
    goals are a surface's answer to parts as thin as an edge, and on the guide they cost a
    third as much (the frog's stomach on oblique 3 mm slices: 3.8 s instead of 9.5 s, 348
    vertices instead of 490). ``measured_on``: the surface (vertices, triangles) the quality
    record's distances are measured against (default: the surface meshed), e.g. the
    unsmoothed marching-cubes surface of a mask. ``candidates``: how many valid extractions
    at neighbouring vertex goals are made; the one kept has the smallest 95th percentile of
    that surface's distance from it over its mean edge. Returns the mesh and its quality
    record.
    Raises BadInput when no valid mesh comes out, after trying larger vertex goals too when
    ``other_goals``.
    """
    started = time.perf_counter()
    surface = TriangleSurface(verts, tris)
    expected_chi = euler_characteristic(verts, tris)
    vertices = vertex_goal(verts, tris, vertices=vertices, edge_length=edge_length, name=name)
    if vertices > 20_000:
        log.warning("%s: remeshing to about %s vertices (Instant Meshes; a large mesh takes "
                    "a minute or more)", name, f"{vertices:,}")
    reached: set[int] = set()
    found: list[QuadMesh] = []
    if guide is not None:
        found = _extract(*guide, vertices, expected_chi, reached, other_goals=other_goals,
                         name=name, candidates=candidates)
    if not found:
        found = _extract(verts, tris, vertices, expected_chi, reached,
                         other_goals=other_goals, name=name, candidates=candidates)
    if not found:
        seen = ", ".join(map(str, sorted(reached))) or "none closed and manifold"
        raise BadInput(f"{name}: Instant Meshes gave no closed manifold quad mesh with Euler "
                       f"characteristic {expected_chi} (reached: {seen}) at up to 3x the "
                       f"{vertices} vertices asked for: parts of the surface thinner than "
                       "an edge (a vessel, a tail) need more vertices (`mesh --vertices`, "
                       "or mesh.vertices in a --config file for `run`), mesh.topology = "
                       "\"sphere\" removes handles, more mesh.smoothing removes thin parts")
    measured = surface if measured_on is None else TriangleSurface(*measured_on)
    relaxed, records = [], []
    for mesh in found:
        mesh = relax_on_surface(mesh, surface, relax_iterations)
        if mesh.signed_volume < 0:
            mesh = QuadMesh(mesh.vertices, mesh.faces[:, ::-1].copy())
        relaxed.append(mesh)
        records.append(quality(mesh, measured))
    # extractions at neighbouring goals differ in where their singularities fall, and so in
    # how closely they follow the organ's narrow parts: keep the one that follows it best
    # for its size (more vertices follow any surface closer)
    scores = [r["surface_to_mesh_p95_mm"] / r["mean_edge_mm"] for r in records]
    best = int(np.argmin(scores))
    mesh, record = relaxed[best], records[best]
    record["extractions_p95_per_edge"] = [round(x, 4) for x in scores]
    record["expected_euler_characteristic"] = int(expected_chi)
    record["seconds"] = time.perf_counter() - started
    return mesh, record


def _extract(verts: np.ndarray, tris: np.ndarray, vertices: int, expected_chi: int,
             reached: set[int], *, other_goals: bool, name: str,
             candidates: int) -> list[QuadMesh]:
    """Valid Instant Meshes extractions (closed, manifold, no valence-2 vertex, Euler
    characteristic ``expected_chi``) of a triangle surface: the first ``candidates`` within
    10 % of ``vertices``, at neighbouring goals; else the last valid one of up to eight goals;
    else, when ``other_goals``, as many of larger goals and their neighbours; else none. The
    Euler characteristics of closed invalid extractions are added to ``reached``."""
    request = max(4, vertices // 4)
    sizes: list[int] = []  # vertex count of each extraction, valid or not

    def attempt(goal: int) -> QuadMesh | None:
        mesh = remove_degenerate(instant_meshes(verts, tris, goal))
        sizes.append(len(mesh.vertices))
        if len(mesh.faces) and mesh.is_closed_manifold and (mesh.valence > 2).all():
            if mesh.euler_characteristic == expected_chi:
                return mesh
            reached.add(int(mesh.euler_characteristic))
        return None

    found: list[QuadMesh] = []
    last = None
    attempts, budget = 0, 8  # eight goals to find one; then the neighbouring goals
    while attempts < budget and len(found) < candidates:
        mesh = attempt(request)
        attempts += 1
        ratio = sizes[-1] / vertices
        if mesh is not None:
            last = mesh
            if 0.9 <= ratio <= 1.1:
                found.append(mesh)
                if len(found) == 1:
                    budget = max(budget, attempts + candidates - 1)
        if sizes[-1] and not 0.9 <= ratio <= 1.1:
            # far from the count asked, valid or not: rescale the goal (Instant Meshes
            # often gives about half the vertices asked on thin, lobed organs)
            request = max(4, int(round(request / ratio)))
        else:
            request += 1  # a neighbouring goal gives Instant Meshes another extraction
    if found:
        return found
    if last is not None:
        return [last]
    if other_goals:
        # parts of the surface about as thin as an edge (a lobe, a neck): other, larger
        # goals, each with its neighbours, up to ``candidates`` valid ones of the first
        # that gives any
        base = max(4, vertices // 4)
        for factor in (1.3, 1.7, 2.2, 3.0):
            for k in range(max(3, candidates)):
                mesh = attempt(int(round(base * factor)) + k)
                if mesh is not None:
                    found.append(mesh)
                    if len(found) == candidates:
                        break
            if found:
                log.warning("%s: no valid mesh at about %d vertices (parts of the surface "
                            "as thin as an edge?); meshed with %d", name, vertices,
                            len(found[0].vertices))
                return found
    return []
