"""Topology repair of a mask below the mesh's resolution: handles and tunnels a quad mesh with
edges of a few mm cannot represent are closed or cut, with the least change of the mask.

Real segmentations carry voxel-scale tunnels (a heart's trabeculae, a kidney's hilum); the
meshed surface must have the topology that the mesh can carry, and every frame of a sequence
the same, so that frame 0's mesh and the tracking targets agree.
"""

from __future__ import annotations

import logging

import numpy as np
from scipy import ndimage

from bladder4d.errors import BadInput
from bladder4d.geometry import euler_characteristic, surface_area
from bladder4d.io.nifti import subgrid_affine, voxel_sizes
from bladder4d.mesh.surface import (
    bounding_box,
    distances_inside,
    enclosed,
    holes_filled,
    largest_component,
    solid_surface,
)

log = logging.getLogger("bladder4d")

TOPOLOGY_MODES = ("auto", "sphere", "keep")


MAX_CHANGE = 0.2  # a repair may change at most this fraction of the organ's voxels
MORPHOLOGY = ("closing", "opening")  # the repairs tried, in this order at each radius
LUMEN = "lumen fill"  # a wall's repair: a closing, then the lumen it encloses filled
# a mask is a wall around a lumen when filling its slices' enclosed holes makes it this much
# deeper (largest distance inside, mm): 2.5-2.7 for the frog's stomach, at most 1.09 for every
# other soft frog organ and 1.00 for tori, whose filled hole is no thicker than their tube
WALL_DEPTH_RATIO = 1.5


# float32 distances: a centre at exactly the radius stays within the ball
_TIE = 1.0 + 1e-6


# a ball of at most this many voxels is applied as a structuring element (about 10x faster
# than the distance transforms for the small radii the repair tries first); larger ones by EDT
SMALL_BALL_VOXELS = 200


def ball(spacing: np.ndarray, radius_mm: float) -> np.ndarray:
    """The voxel offsets within ``radius_mm`` of the centre on a grid of ``spacing`` mm, as a
    bool structuring element (an ellipsoid in voxels on an anisotropic grid)."""
    half = np.floor(radius_mm / np.asarray(spacing) + 1e-9).astype(int)
    offsets = np.ogrid[tuple(slice(-k, k + 1) for k in half)]
    return np.sqrt(sum((o * d) ** 2 for o, d in zip(offsets, spacing, strict=True))) <= radius_mm


def morphology(mask: np.ndarray, spacing: np.ndarray, radius_mm: float,
               operation: str) -> np.ndarray:
    """Closing or opening of ``mask`` by a ball of ``radius_mm`` (world mm on a grid of
    ``spacing``): dilation is "within r of the mask", erosion "more than r from the
    background". A small ball is a structuring element; a larger one goes through exact
    Euclidean distance transforms, whose cost does not grow with r (the same sets: both
    compare centre distances with r). The grid is padded so that the ball never meets its
    border."""
    pad = int(np.ceil(radius_mm / spacing.min())) + 2
    m = np.pad(mask, pad)
    element = ball(spacing, radius_mm)
    if element.sum() <= SMALL_BALL_VOXELS:
        def dilate(x):
            return ndimage.binary_dilation(x, element)

        def erode(x):
            return ndimage.binary_erosion(x, element)
    else:
        def dilate(x):
            return distances_inside(~x, spacing) <= radius_mm * _TIE

        def erode(x):
            return distances_inside(x, spacing) > radius_mm * _TIE

    out = erode(dilate(m)) if operation == "closing" else dilate(erode(m))
    return out[pad:-pad, pad:-pad, pad:-pad]


def slice_holes_filled(mask: np.ndarray, rounds: int = 2) -> np.ndarray:
    """``mask`` (X, Y, Z) bool with the enclosed holes of every 2D slice filled, along each
    axis in turn, ``rounds`` times: a tube's lumen is filled in the slices across it, its
    open ends capped. The background is labelled with in-plane connectivity (each slice on
    its own, all in one pass); a hole is a label that meets no edge of its slice."""
    for _ in range(rounds):
        for axis in range(3):
            plane = np.zeros((3, 3, 3), dtype=bool)
            plane[tuple(1 if a == axis else slice(None) for a in range(3))] = (
                ndimage.generate_binary_structure(2, 1))
            labels, _ = ndimage.label(~mask, structure=plane)
            across = np.moveaxis(labels, axis, 0)  # outside: what reaches its slice's edge
            mask = enclosed(labels, (across[:, 0], across[:, -1], across[:, :, 0],
                                     across[:, :, -1]))
    return mask


def wall_lumen(solid: np.ndarray, spacing: np.ndarray) -> np.ndarray | None:
    """``solid`` (X, Y, Z) bool with its slices' holes filled (:func:`slice_holes_filled`)
    when it is a wall around a lumen (a hollow organ labelled by its wall, such as a stomach),
    else None. A wall is a mask that the filling makes at least :data:`WALL_DEPTH_RATIO`
    times deeper (the largest distance from the background, in mm on a grid of
    ``spacing``); a tunnel or a torus's hole adds no depth."""
    filled = slice_holes_filled(solid)
    if (filled ^ solid).sum() < 0.1 * solid.sum():
        return None  # no lumen worth the distance transforms
    pad = np.pad(solid, 1), np.pad(filled, 1)
    depth = [float(distances_inside(m, spacing).max()) for m in pad]
    return filled if depth[1] >= WALL_DEPTH_RATIO * depth[0] else None


def apply_repair(mask: np.ndarray, spacing: np.ndarray, operation: str,
                 radius_mm: float) -> np.ndarray:
    """One repair of ``mask``: a closing or opening by a ball of ``radius_mm``
    (:func:`morphology`), or :data:`LUMEN` (a closing of ``radius_mm``, none when 0, then
    :func:`slice_holes_filled`), the largest component kept, cavities filled."""
    if operation == LUMEN:
        closed = morphology(mask, spacing, radius_mm, "closing") if radius_mm > 0 else mask
        return _largest(slice_holes_filled(closed))
    return _largest(morphology(mask, spacing, radius_mm, operation))


def _given_repair(part: np.ndarray, spacing: np.ndarray,
                  repair: tuple[str, float]) -> np.ndarray:
    """``part`` with ``repair`` (operation, radius mm: :func:`apply_repair`) applied, or
    ``part`` itself where the repair is none (no operation, or a morphology of radius 0)."""
    operation, radius = repair
    if operation == LUMEN or (operation in MORPHOLOGY and radius > 0):
        return apply_repair(part, spacing, operation, float(radius))
    return part


def repaired_as(mask: np.ndarray, affine: np.ndarray, repair: tuple[str, float],
                name: str = "mask") -> tuple[np.ndarray, int]:
    """The largest component of ``mask`` (X, Y, Z) bool, cavities filled, with one given
    ``repair`` (operation, radius mm; as :func:`apply_repair`, "none" for none) and no
    search: a later frame of a sequence cleaned as its reference frame was, whatever its
    own topology. On the organ's box. Returns the solid (same shape) and the voxels the
    repair changed."""
    solid = largest_component(mask, name)
    box = bounding_box(solid, pad=1)  # a closing stays within the box
    original = solid[box]
    part = _given_repair(original, voxel_sizes(affine), repair)
    changed = 0 if part is original else int((part ^ original).sum())
    return _in_place(solid, box, part, original), changed


def fill_lumen(mask: np.ndarray, affine: np.ndarray, radius_mm: float,
               name: str = "mask") -> np.ndarray:
    """A frame of a wall as the organ it bounds: the largest component of ``mask``
    (X, Y, Z) bool, closed by ``radius_mm`` and its lumen filled (:data:`LUMEN`, the repair
    the mesh was made with), on the organ's box. Same shape as ``mask``."""
    return repaired_as(mask, affine, (LUMEN, radius_mm), name)[0]


def _largest(mask: np.ndarray) -> np.ndarray:
    labels, n = ndimage.label(mask)
    if n <= 1:
        return holes_filled(mask)
    keep = np.bincount(labels.ravel())[1:].argmax() + 1
    return holes_filled(labels == keep)


def repair_topology(
    solid: np.ndarray,
    affine: np.ndarray,
    euler_of,
    *,
    mode: str = "auto",
    edge_length_mm: float = 5.0,
    before: int | None = None,
    lumen: np.ndarray | None = None,
) -> tuple[np.ndarray, dict]:
    """Close or cut the handles of ``solid`` (X, Y, Z) bool, one filled component.

    ``euler_of(mask)`` gives the Euler characteristic of the surface that will be meshed.
    Candidates are the closing and the opening by balls of growing radius (world mm, so
    anisotropy-aware), the largest component kept, none changing more than
    :data:`MAX_CHANGE` of the organ; of those with the highest Euler characteristic, the
    smallest change wins. Modes: ``sphere`` (genus 0, radius up to a quarter of the organ's
    smallest extent), ``auto`` (only handles smaller than about one edge: radius up to half of
    ``edge_length_mm``; larger handles, such as a torus's, stay), ``keep`` (no change).
    ``before``: the solid's Euler characteristic when the caller knows it. ``lumen``: where
    ``solid`` is a wall around a lumen, the solid with its lumen filled (:func:`wall_lumen`).
    A wall is filled, genus 0 or not, by closings of growing radius from none, each followed
    by :func:`slice_holes_filled`, until genus 0, in modes ``auto`` and ``sphere``. Returns
    the mask and a record: Euler characteristic before/after, voxels changed, the operation and its
    radius (mm), the largest change (mm from the original surface). Raises BadInput in mode
    ``sphere``, or for a wall, when no candidate reaches genus 0.
    """
    if mode not in TOPOLOGY_MODES:
        raise BadInput(f"mesh.topology must be one of {', '.join(TOPOLOGY_MODES)}, got {mode!r}")
    before = euler_of(solid) if before is None else before
    record = {"topology": mode, "euler_before": before, "euler_after": before,
              "voxels_changed": 0, "operation": "none", "radius_mm": 0.0,
              "largest_change_mm": 0.0, "lumen_voxels": 0}
    spacing = voxel_sizes(affine)
    wall = lumen is not None
    if mode == "keep" or (before >= 2 and not wall):
        return solid, record
    # a wall around a lumen is meshed as the organ it bounds: its lumen filled, genus 0
    organ = lumen if wall else solid  # what the change is counted against
    operations = (LUMEN,) if wall else MORPHOLOGY
    extent = np.array([s.stop - s.start for s in ndimage.find_objects(solid.astype(np.uint8))[0]])
    limit = (edge_length_mm / 2 if mode == "auto" and not wall
             else max(0.25 * float((extent * spacing).min()), 2 * spacing.max()))
    step = float(spacing.min())
    # radii from one voxel up, half-voxel steps at first, then growing by a quarter each
    grid = np.unique(np.round(np.concatenate([step * np.arange(1.0, 3.01, 0.5),
                                              step * 3.0 * 1.25 ** np.arange(1, 30)]), 6))
    radii = grid[grid <= limit + 1e-9] if limit >= step else np.array([step])
    if wall:
        radii = np.concatenate([[0.0], radii])  # the lumen filled without a closing first
    best = None  # (euler, -changed, radius, operation, mask)
    done: set[str] = set()  # operations that reached genus 0 or the change cap
    cap = MAX_CHANGE * organ.sum()
    for radius in radii:
        for operation in operations:
            if operation in done:  # a larger radius only changes more
                continue
            candidate = (_largest(organ) if wall and radius == 0  # the fill without closing
                         else apply_repair(solid, spacing, operation, float(radius)))
            changed = int((candidate ^ organ).sum())
            if not candidate.any() or changed > cap:
                done.add(operation)
                continue
            euler = euler_of(candidate)
            if euler >= 2:
                done.add(operation)
            key = (euler, -changed)
            if best is None or key > best[:2]:
                best = (euler, -changed, float(radius), operation, candidate)
        if len(done) == len(operations) or (best is not None and best[0] >= 2):
            break  # the smallest radius that reaches genus 0: larger ones change more
    if (best is None or (best[0] <= before and not wall)
            or ((mode == "sphere" or wall) and best[0] < 2)):
        if mode == "sphere" or wall:
            what = "the wall's lumen filled after closings" if wall else "closing or opening"
            raise BadInput(f"cannot make the mask a sphere topologically (Euler "
                           f"characteristic {before}) by {what} up to "
                           f"{limit:.1f} mm with at most {MAX_CHANGE:.0%} of its voxels "
                           "changed; clean the segmentation, or set mesh.topology = \"keep\" "
                           "to mesh it as it is")
        return solid, record
    euler, changed, radius, operation, repaired = best
    # distance of each changed voxel from the original surface (mm): added voxels lie
    # outside it, removed ones inside (a closing only adds, an opening mostly removes)
    # (a wall's: from the outer surface of the wall and its lumen)
    largest = 0.0
    for changed_side, side in ((repaired & ~organ, ~organ), (organ & ~repaired, organ)):
        if changed_side.any():
            depth = distances_inside(side, spacing)
            largest = max(largest, float(depth[changed_side].max()))
    record.update(euler_after=euler, voxels_changed=int((repaired ^ solid).sum()),
                  operation=operation, radius_mm=radius, largest_change_mm=largest,
                  lumen_voxels=int((organ & ~solid).sum()))
    return repaired, record


def describe_repair(record: dict) -> str:
    """One line for a repair record of :func:`repair_topology`."""
    if record["operation"] == LUMEN:
        closing = (f" after a closing of {record['radius_mm']:.1f} mm"
                   if record["radius_mm"] else "")
        beyond = record["voxels_changed"] - record["lumen_voxels"]
        return (f"the mask is a wall around a lumen: its lumen filled{closing} (Euler "
                f"characteristic {record['euler_before']} -> {record['euler_after']}; "
                f"{record['lumen_voxels']} voxels of lumen and {beyond} more changed, at most "
                f"{record['largest_change_mm']:.1f} mm from the wall's outer surface)")
    article = "an" if record["operation"][0] in "aeiou" else "a"
    return (f"topology repaired by {article} {record['operation']} of "
            f"{record['radius_mm']:.1f} mm "
            f"(Euler characteristic {record['euler_before']} -> {record['euler_after']}, "
            f"{record['voxels_changed']} voxels changed, at most "
            f"{record['largest_change_mm']:.1f} mm from the surface)")


def organ_surface(mask: np.ndarray, affine: np.ndarray, *, smoothing_mm: float, topology: str,
                  vertices: int, edge_length_mm: float = 0.0, name: str = "mask"):
    """The organ as one filled solid (X, Y, Z) bool with the topology its mesh can carry, and
    that solid's smoothed marching-cubes surface (vertices (V, 3) world mm, triangles (F, 3)).

    The largest component, cavities filled (:func:`largest_component`), then
    :func:`repair_topology` judged on the surface that is meshed (marching cubes after the
    ``smoothing_mm`` Gaussian). The mesh's edge is ``edge_length_mm`` or, when 0, the edge of
    ``vertices`` quads over that surface's area. A wall around a lumen (:func:`wall_lumen`)
    is filled whatever its topology (a cup as a porous tube). The frames of a sequence after
    the one a mesh is made from get that frame's repair alone (:func:`repaired_as`). Works
    on the organ's box. Returns (solid, (verts, tris), repair record).
    """
    solid = largest_component(mask, name)
    spacing = voxel_sizes(affine)
    box = bounding_box(solid, pad=1)  # morphology and surfaces pad for themselves
    part = solid[box]
    box_affine = subgrid_affine(affine, [b.start for b in box])  # the box's own affine

    judged: list[tuple[np.ndarray, tuple]] = []  # each candidate judged, with its surface

    def euler_of(m):
        judged.append((m, solid_surface(m, box_affine, smoothing_mm)))
        return euler_characteristic(*judged[-1][1])

    verts, tris = solid_surface(part, box_affine, smoothing_mm)
    before = euler_characteristic(verts, tris)
    # a wall is filled also without handles, as a cup is
    lumen = wall_lumen(part, spacing) if topology != "keep" else None
    record = {"topology": topology, "euler_before": before, "euler_after": before,
              "voxels_changed": 0, "operation": "none", "radius_mm": 0.0,
              "largest_change_mm": 0.0, "lumen_voxels": 0}
    if (before >= 2 and lumen is None) or topology == "keep":
        return solid, (verts, tris), record
    if edge_length_mm <= 0:
        edge_length_mm = float(np.sqrt(surface_area(verts, tris) / max(vertices, 1)))
    try:
        repaired, searched = repair_topology(part, box_affine, euler_of, mode=topology,
                                             edge_length_mm=edge_length_mm, before=before,
                                             lumen=lumen)
    except BadInput as exc:
        raise BadInput(f"{name}: {exc}") from None
    if searched["voxels_changed"]:  # the winner's surface, as judged (none: made now)
        found = next((surface for m, surface in judged if m is repaired), None)
        verts, tris = (found if found is not None
                       else solid_surface(repaired, box_affine, smoothing_mm))
        record = {**searched, "voxels_changed": int((repaired ^ part).sum())}
    return _in_place(solid, box, repaired, part), (verts, tris), record


def _in_place(solid: np.ndarray, box, part: np.ndarray, original: np.ndarray) -> np.ndarray:
    """``solid`` with its box replaced by ``part`` (a new array only when it changed)."""
    if part is original:
        return solid
    out = np.zeros_like(solid)
    out[box] = part
    return out


def organ_solid(mask: np.ndarray, affine: np.ndarray, **options) -> tuple[np.ndarray, dict]:
    """:func:`organ_surface` without the surface: (solid, repair record)."""
    solid, _, record = organ_surface(mask, affine, **options)
    return solid, record
