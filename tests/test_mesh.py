import json

import nibabel as nib
import numpy as np
import pytest

from bladder4d import config, pipeline
from bladder4d.errors import BadInput
from bladder4d.io import read_stage
from bladder4d.mesh import QuadMesh, load_mesh_file, mask_surface, quad_remesh
from bladder4d.mesh.build import mesh_mask
from tests.conftest import shared_file


def check_mesh(mesh: QuadMesh, record: dict, chi: int, target: int, voxel: float):
    assert mesh.faces.shape[1] == 4
    assert mesh.is_closed_manifold
    assert mesh.euler_characteristic == chi
    assert mesh.signed_volume > 0
    assert (mesh.valence > 2).all()
    assert abs(len(mesh.vertices) - target) <= 0.2 * target
    assert len(np.unique(mesh.vertices.round(9), axis=0)) == len(mesh.vertices)
    assert record["surface_distance_mean_mm"] <= 0.5 * voxel
    assert record["min_quad_angle_deg"] > 0


def mesh_of(path, label=None, vertices=342):
    cfg = config.defaults()
    cfg["mesh"]["vertices"] = vertices
    mesh, record, seq = pipeline.mesh_from(path, cfg, 0, label)
    return mesh, record, seq


def test_phantom_mesh_is_a_clean_pure_quad_sphere(phantom_files):
    mesh, record, _ = mesh_of(phantom_files[0])
    check_mesh(mesh, record, 2, 342, 1.0)


@pytest.mark.parametrize("name,chi", [("sphere_example.nii.gz", 2),
                                      ("ellipsoid_example.nii.gz", 2), ("torus2.nii.gz", 0)])
def test_dynpelvis_shapes(name, chi):
    mesh, record, _ = mesh_of(shared_file(f"dynpelvis/{name}"), vertices=400)
    check_mesh(mesh, record, chi, 400, 1.0)


def test_frog_organ_with_anisotropic_voxels():
    # the spleen (chi = 2); the kidney has handles (chi = -12) that 342 vertices cannot carry
    mesh, record, seq = mesh_of(shared_file("frog/frog_labels.nii.gz"), label=14)
    assert np.allclose(seq.spacing, [1, 1, 1.5])
    check_mesh(mesh, record, record["expected_euler_characteristic"], 342, 1.0)


def test_same_input_same_mesh(phantom_files):
    a, _, _ = mesh_of(phantom_files[0])
    b, _, _ = mesh_of(phantom_files[0])
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)


def test_flipped_affine_gives_the_mirrored_mesh(tmp_path):
    g = np.indices((40, 40, 40)).astype(float)
    mask = ((g[0] - 18) / 12) ** 2 + ((g[1] - 20) / 9) ** 2 + ((g[2] - 21) / 7) ** 2 < 1
    flipped = np.diag([-1.0, 1, 1, 1])
    flipped[0, 3] = 39.0
    v1, f1 = mask_surface(mask, np.eye(4))
    v2, f2 = mask_surface(mask[::-1], flipped)  # the same world object stored flipped
    a, _ = quad_remesh(v1, f1, vertices=200)
    b, _ = quad_remesh(v2, f2, vertices=200)
    assert a.signed_volume > 0 and b.signed_volume > 0
    assert abs(a.signed_volume - b.signed_volume) / a.signed_volume < 0.02
    # the flipped copy's world surface is the same surface (a mirrored voxel array)
    from bladder4d.geometry import TriangleSurface

    assert TriangleSurface(v1, f1).distance(b.vertices).mean() < 0.1


def test_capped_faces_close_a_box_with_an_open_side():
    import trimesh

    from bladder4d.mesh.meshfile import capped_faces

    box = trimesh.creation.box((2.0, 3.0, 4.0))
    normals = box.face_normals
    open_box = box.faces[normals[:, 2] < 0.5]  # the top removed: one square hole
    verts, faces = capped_faces(np.asarray(box.vertices), open_box)
    capped = trimesh.Trimesh(verts, faces, process=False)
    assert len(verts) == len(box.vertices) + 1 and len(faces) == len(open_box) + 4
    assert capped.is_watertight and capped.is_winding_consistent
    assert capped.volume == pytest.approx(24.0)


def test_open_bunny_is_capped_and_meshed_whatever_its_unit(tmp_path):
    """The scanned bunny (in metres, five holes in its base, the widest a quarter of its
    length) is closed by capping its holes; the same scan in mm gives the same surface x 1000,
    and the closed surface lies on the scan."""
    import trimesh

    from bladder4d.geometry import TriangleSurface

    path = shared_file("meshes/stanford_bunny.ply")
    verts, tris = load_mesh_file(path)
    closed = trimesh.Trimesh(verts, tris, process=False)
    assert closed.is_watertight and closed.euler_number == 2 and closed.volume > 0
    scan = trimesh.load(path, process=False)
    pitch = scan.extents.max() / 120  # the voxels the surface is closed on
    assert TriangleSurface(verts, tris).distance(scan.vertices).mean() < 0.25 * pitch
    scan.apply_scale(1000.0)
    scan.export(tmp_path / "bunny_mm.ply")
    verts_mm, tris_mm = load_mesh_file(tmp_path / "bunny_mm.ply")
    assert np.array_equal(tris_mm, tris) and np.abs(verts_mm - 1000 * verts).max() < 1e-3
    mesh, _ = quad_remesh(verts_mm, tris_mm, vertices=342)
    assert mesh.is_closed_manifold and mesh.euler_characteristic == 2
    assert mesh.signed_volume > 0 and (mesh.valence > 2).all()


def test_an_open_sheet_gets_a_clear_error(tmp_path):
    import trimesh

    sheet = trimesh.creation.box((10.0, 10.0, 1.0))
    sheet = trimesh.Trimesh(sheet.vertices, sheet.faces[sheet.face_normals[:, 2] > 0.5])
    sheet.export(tmp_path / "sheet.ply")
    with pytest.raises(BadInput, match="open and its holes cannot be closed"):
        load_mesh_file(tmp_path / "sheet.ply")


def test_watertight_torus_file_remeshes_with_chi_0():
    verts, tris = load_mesh_file(shared_file("meshes/torus.stl"))
    mesh, record = quad_remesh(verts, tris, vertices=342)
    assert mesh.is_closed_manifold and mesh.signed_volume > 0 and mesh.euler_characteristic == 0


def test_a_coarse_guide_gives_a_mesh_on_the_full_surface():
    """Instant Meshes on a marching-cubes guide of step 3: the mesh is valid, relaxed onto
    the full surface (distance measured there) and about the size asked."""
    from bladder4d.mesh.build import guide_step
    from bladder4d.mesh.surface import solid_surface

    n = 96
    g = np.indices((n, n, n)).astype(float) - (n - 1) / 2
    solid = (g[0] / 40) ** 2 + (g[1] / 30) ** 2 + (g[2] / 24) ** 2 <= 1
    verts, tris = solid_surface(solid, np.eye(4), 0.5)
    # the step keeps >= 40 triangles a vertex asked: 1 for this surface's 36,000
    assert guide_step(len(tris), 342) == 1 and guide_step(9 * 40 * 342, 342) == 3
    guide = solid_surface(solid, np.eye(4), 0.5, 3)
    mesh, record = quad_remesh(verts, tris, vertices=342, guide=guide)
    assert mesh.is_closed_manifold and mesh.euler_characteristic == 2
    assert 0.8 * 342 <= len(mesh.vertices) <= 1.2 * 342
    assert record["surface_distance_max_mm"] < 0.05  # on the full surface, not the guide's


def _lobed_body():
    """An elongated body with a lobe, whose valid extractions differ in how closely they
    follow the fold between: its marching-cubes surface (vertices, triangles) and that
    surface as a TriangleSurface."""
    from bladder4d.geometry import TriangleSurface

    n = 64
    g = np.indices((n, n, n)).astype(float) - (n - 1) / 2
    solid = (((g[0] / 26) ** 2 + (g[1] / 12) ** 2 + (g[2] / 12) ** 2 <= 1)
             | ((g[0] - 10) ** 2 + (g[1] - 8) ** 2 + g[2] ** 2 <= 11**2))
    verts, tris = mask_surface(solid, np.eye(4), 0.5)
    return verts, tris, TriangleSurface(verts, tris)


def _relaxed_scores(found, surface):
    """Each extraction's surface-to-mesh 95th percentile over its mean edge, relaxed onto
    the surface as the remesh relaxes it."""
    from bladder4d.mesh import quality, remesh

    records = [quality(remesh.relax_on_surface(m, surface, 10), surface) for m in found]
    return [r["surface_to_mesh_p95_mm"] / r["mean_edge_mm"] for r in records]


def test_the_remesh_keeps_the_extraction_that_follows_the_organ_best():
    """Of the valid extractions at neighbouring goals, the mesh kept is the one whose 95th
    percentile of surface-to-mesh distance, over its mean edge, is the smallest."""
    from bladder4d.mesh import remesh

    verts, tris, surface = _lobed_body()
    found = remesh._extract(verts, tris, 342, 2, set(), other_goals=False, name="lobe",
                            candidates=3)
    assert len(found) == 3
    scores = _relaxed_scores(found, surface)
    assert len(set(np.round(scores, 6))) == 3  # three different meshes to choose from
    mesh, record = quad_remesh(verts, tris, vertices=342, candidates=3)
    _, first_record = quad_remesh(verts, tris, vertices=342, candidates=1)
    kept = record["surface_to_mesh_p95_mm"] / record["mean_edge_mm"]
    assert kept == pytest.approx(min(scores), rel=1e-9) and kept < scores[0]
    assert record["extractions_p95_per_edge"] == pytest.approx(scores, abs=1e-4)
    assert first_record["extractions_p95_per_edge"] == pytest.approx(scores[:1], abs=1e-4)
    assert first_record["surface_to_mesh_p95_mm"] / first_record["mean_edge_mm"] == (
        pytest.approx(scores[0], rel=1e-9))
    assert mesh.is_closed_manifold and mesh.euler_characteristic == 2


def test_the_larger_goals_fallback_also_keeps_the_closest_of_its_neighbours(monkeypatch,
                                                                          caplog):
    """Where no extraction near the count asked is valid (forced here: Instant Meshes' goals
    below 2.2x the first are answered with an empty mesh), the larger goals are tried, their
    neighbouring goals compared as the first ones are, and the closest kept, with a
    warning."""
    from bladder4d.mesh import remesh

    verts, tris, surface = _lobed_body()
    real, goals = remesh.instant_meshes, []

    def first_goals_fail(v, t, request):
        goals.append(request)
        if request < 2.2 * (342 // 4):
            return QuadMesh(np.zeros((0, 3)), np.zeros((0, 4), dtype=np.int64))
        return real(v, t, request)

    monkeypatch.setattr(remesh, "instant_meshes", first_goals_fail)
    found = remesh._extract(verts, tris, 342, 2, set(), other_goals=True, name="lobe",
                            candidates=3)
    assert len(found) >= 2 and min(goals) < 2.2 * 85 <= max(goals)
    scores = _relaxed_scores(found, surface)
    with caplog.at_level("WARNING", logger="bladder4d"):
        mesh, record = quad_remesh(verts, tris, vertices=342, candidates=3)
    assert "no valid mesh at about 342 vertices" in caplog.text
    kept = record["surface_to_mesh_p95_mm"] / record["mean_edge_mm"]
    assert kept == pytest.approx(min(scores), rel=1e-9) and kept < scores[0]
    assert mesh.is_closed_manifold and mesh.euler_characteristic == 2


def test_bad_inputs(tmp_path):
    cfg = config.defaults()
    specks = np.zeros((20, 20, 20), np.uint8)
    specks[2, 2, 2] = specks[10, 10, 10] = 1
    nib.save(nib.Nifti1Image(specks, np.eye(4)), str(tmp_path / "specks.nii.gz"))
    with pytest.raises(BadInput, match="specks"):
        pipeline.mesh_from(tmp_path / "specks.nii.gz", cfg)
    cfg["mesh"]["vertices"] = 5
    with pytest.raises(BadInput, match="minimum"):
        pipeline.mesh_from(tmp_path / "specks.nii.gz", cfg)
    # micrometre voxels (an affine in metres labelled mm): refused before the 0.5 mm
    # smoothing's padding asks for ~100 GiB
    cfg = config.defaults()
    ball_mask = ((np.indices((30, 30, 30)) - 15.0) ** 2).sum(0) < 100
    nib.save(nib.Nifti1Image(ball_mask.astype(np.uint8), np.diag([1e-3, 1e-3, 1e-3, 1.0])),
             str(tmp_path / "metres.nii.gz"))
    with pytest.raises(BadInput, match="500 voxels of 0.001 mm: .* 103 GiB; check the voxel"):
        pipeline.mesh_from(tmp_path / "metres.nii.gz", cfg)


def _torus(n: int, major: float, minor: float) -> np.ndarray:
    g = np.indices((n, n, n)).astype(float) - (n - 1) / 2
    ring = np.sqrt(g[0] ** 2 + g[1] ** 2) - major
    return ring**2 + g[2] ** 2 <= minor**2


def _euler(mask):
    from bladder4d.mesh.surface import solid_surface
    from bladder4d.mesh.topology import euler_characteristic

    return euler_characteristic(*solid_surface(mask, np.eye(4), 0.5))


def test_a_voxel_scale_tunnel_is_closed_and_a_large_hole_kept():
    from bladder4d.mesh.topology import organ_solid
    from tests.conftest import ball

    organ = ball(40, 14.0)
    organ[19:21, 19:21, :] = False  # a 2-voxel tunnel through the ball: genus 1
    assert _euler(organ) == 0
    solid, record = organ_solid(organ, np.eye(4), smoothing_mm=0.5, topology="auto",
                                vertices=342)
    assert record["euler_before"] == 0 and record["euler_after"] == 2 == _euler(solid)
    assert record["operation"] == "closing"
    assert 0 < record["voxels_changed"] < 0.02 * organ.sum()
    assert record["largest_change_mm"] <= 2.0
    # a torus's hole is far larger than an edge: auto keeps it, sphere refuses to fake it
    torus = _torus(48, 13.0, 6.0)
    kept, record = organ_solid(torus, np.eye(4), smoothing_mm=0.5, topology="auto",
                               vertices=342)
    assert record["euler_after"] == 0 and (kept == torus).all()
    with pytest.raises(BadInput, match="cannot make the mask a sphere"):
        organ_solid(torus, np.eye(4), smoothing_mm=0.5, topology="sphere", vertices=342)
    with pytest.raises(BadInput, match="mesh.topology must be one of"):
        organ_solid(organ, np.eye(4), smoothing_mm=0.5, topology="genus0", vertices=342)


def test_a_plate_of_more_handles_than_a_quad_mesh_carries_is_refused_at_once():
    """A plate with 16 holes far larger than an edge (genus 16): no quad mesh of ~100
    vertices carries it (a quad mesh of V vertices and genus g has mean valence 4 + 8 (g -
    1) / V), and it is refused at once in one message naming its handles, with no remeshing
    tried; two large handles are still meshed as they are."""
    import time

    plate = np.zeros((68, 68, 12), dtype=bool)
    plate[4:64, 4:64, 4:8] = True
    for i in range(4):
        for j in range(4):
            plate[8 + 12 * i : 16 + 12 * i, 8 + 12 * j : 16 + 12 * j, :] = False
    assert _euler(plate) == 2 - 2 * 16
    started = time.perf_counter()
    with pytest.raises(BadInput, match=r"\d+ handles larger than the mesh's edges remain .* "
                                       r"carries at most 6\. Segment one organ"):
        mesh_mask(plate, np.eye(4), vertices=100)
    assert time.perf_counter() - started < 10
    # a slab with two holes: genus 2, meshed with its handles
    two = np.zeros((44, 44, 20), dtype=bool)
    two[4:40, 4:24, 6:14] = True
    two[10:18, 10:18, :] = False
    two[26:34, 10:18, :] = False
    mesh, record = mesh_mask(two, np.eye(4), vertices=200)
    assert mesh.euler_characteristic == -2


def test_the_quality_record_measures_what_the_mesh_cuts_off():
    from bladder4d.geometry import TriangleSurface
    from bladder4d.mesh import quality
    from tests.conftest import ball

    organ = ball(48, 12.0)
    mesh, _ = quad_remesh(*mask_surface(organ, np.eye(4), 0.5), vertices=342)
    tailed = organ.copy()
    tailed[36:46, 22:26, 22:26] = True  # a 4-voxel tail, 10 voxels beyond the ball
    near = quality(mesh, TriangleSurface(*mask_surface(organ, np.eye(4), 0.5)))
    far = quality(mesh, TriangleSurface(*mask_surface(tailed, np.eye(4), 0.5)))
    assert near["surface_to_mesh_max_mm"] < 1.0 and near["surface_to_mesh_mean_mm"] < 0.3
    assert 9.0 < far["surface_to_mesh_max_mm"] < 11.5  # the tail's tip
    assert far["surface_distance_mean_mm"] == pytest.approx(near["surface_distance_mean_mm"],
                                                             abs=0.05)


def test_an_organ_cut_by_the_field_of_view_is_meshed_and_named(caplog):
    """A ball whose top the image's last slices cut off: meshed closed (flat there), counted
    in the quality record and named in a warning; the whole ball is not."""
    from tests.conftest import ball

    organ = ball(32, 11.0)
    whole, whole_record = mesh_mask(organ, np.eye(4), vertices=200, name="whole")
    with caplog.at_level("WARNING", logger="bladder4d"):
        cut, record = mesh_mask(organ[:, :, :24], np.eye(4), vertices=200, name="cut")
    assert whole_record["border_voxels"] == 0 and "whole: the organ reaches" not in caplog.text
    assert record["border_voxels"] == int(organ[:, :, 23].sum())
    assert "cut: the organ reaches the image border" in caplog.text
    assert cut.euler_characteristic == 2 and cut.vertices[:, 2].max() <= 23.5


def test_edges_finer_than_the_voxels_are_named(caplog):
    """A mesh asked for more vertices than its voxels carry (edges under half a voxel) is
    made and named in a warning; one at a voxel-scale count is not."""
    from tests.conftest import ball

    organ = ball(20, 6.0)
    with caplog.at_level("WARNING", logger="bladder4d"):
        _, coarse = mesh_mask(organ, np.eye(4), vertices=200, name="coarse")
        fine_mesh, fine = mesh_mask(organ, np.eye(4), vertices=3000, name="fine")
    assert coarse["mean_edge_mm"] > 0.5 and "coarse: the mesh's" not in caplog.text
    assert fine["mean_edge_mm"] < 0.5 and fine_mesh.is_closed_manifold
    assert "fine: the mesh's" in caplog.text and "under half its 1 mm voxels" in caplog.text


def _porous_shell(n: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """The 3-voxel wall of a domed ball, open at both ends along z (openings of radius 4, as
    a stomach's are) with four pores through it, and the solid the wall bounds (its lumen
    filled, the openings capped: the domed ball)."""
    from scipy import ndimage

    from tests.conftest import ball

    organ = ball(n, 11.0) | ball(n, 7.0, centre=((n - 1) / 2, (n - 1) / 2, (n - 1) / 2 + 9))
    g = np.indices((n, n, n)).astype(float) - (n - 1) / 2
    wall = organ & ~ndimage.binary_erosion(organ, iterations=3) & (np.hypot(g[0], g[1]) > 4)
    for z, axis in ((-5, 0), (0, 1), (3, 0), (6, 1)):  # pores of radius 1.5 across the wall
        other = 1 - axis
        wall &= ~((np.hypot(g[other], g[2] - z) <= 1.5) & (g[axis] > 0))
    return wall, organ


def test_slice_holes_are_filled_as_slice_by_slice_fills():
    from scipy import ndimage

    from bladder4d.mesh.topology import slice_holes_filled

    rng = np.random.default_rng(3)
    mask = ndimage.binary_opening(rng.random((30, 26, 22)) < 0.55)
    expected = mask.copy()
    for _ in range(2):
        for axis in range(3):
            moved = np.moveaxis(expected, axis, 0).copy()
            for k in range(moved.shape[0]):
                moved[k] = ndimage.binary_fill_holes(moved[k])
            expected = np.moveaxis(moved, 0, axis)
    assert (slice_holes_filled(mask) == expected).all() and (expected & ~mask).any()


def test_a_wall_around_a_lumen_is_meshed_as_the_organ_it_bounds():
    from bladder4d.mesh.topology import (
        LUMEN,
        describe_repair,
        organ_solid,
        repaired_as,
        wall_lumen,
    )
    from tests.conftest import ball

    wall, organ = _porous_shell()
    assert _euler(wall) < 0
    assert wall_lumen(wall, np.ones(3)) is not None
    # a torus's hole and a tunnel add no depth: neither is a wall
    assert wall_lumen(_torus(48, 13.0, 6.0), np.ones(3)) is None
    tunnel = ball(40, 14.0)
    tunnel[19:21, 19:21, :] = False
    assert wall_lumen(tunnel, np.ones(3)) is None
    for topology in ("auto", "sphere"):
        solid, record = organ_solid(wall, np.eye(4), smoothing_mm=0.5, topology=topology,
                                    vertices=342)
        assert record["operation"] == LUMEN and record["euler_after"] == 2 == _euler(solid)
        assert (solid & ~wall).sum() == record["voxels_changed"]  # only added: wall kept
        assert (solid ^ organ).sum() <= 0.02 * organ.sum()  # the lumen filled, ends capped
        assert record["lumen_voxels"] > 0.5 * wall.sum()
        assert "wall around a lumen" in describe_repair(record)
    kept, record = organ_solid(wall, np.eye(4), smoothing_mm=0.5, topology="keep",
                               vertices=342)
    assert record["operation"] == "none" and (kept == wall).all()
    # a cup-shaped wall has no handle, and is filled all the same
    g = np.indices((40, 40, 40)).astype(float) - 19.5
    r = np.sqrt((g**2).sum(0))
    cup = (r >= 8) & (r <= 11) & (g[2] <= 2)
    assert _euler(cup) == 2 and wall_lumen(cup, np.ones(3)) is not None
    solid, record = organ_solid(cup, np.eye(4), smoothing_mm=0.5, topology="auto",
                                vertices=342)
    assert record["operation"] == LUMEN and (solid ^ ((r <= 11) & (g[2] <= 2))).sum() == 0
    # a later frame given the reference frame's lumen fill gets the same solid
    filled, record = organ_solid(wall, np.eye(4), smoothing_mm=0.5, topology="sphere",
                                 vertices=342)
    later, changed = repaired_as(wall, np.eye(4), (LUMEN, record["radius_mm"]))
    assert (later == filled).all() and changed == record["voxels_changed"] > 0


@pytest.mark.parametrize("small_ball", [0, 10**6])  # distance transforms only / elements only
def test_distance_transform_morphology_equals_a_ball_element_on_thick_slices(monkeypatch,
                                                                            small_ball):
    from scipy import ndimage

    from bladder4d.mesh import topology
    from bladder4d.mesh.topology import morphology

    monkeypatch.setattr(topology, "SMALL_BALL_VOXELS", small_ball)
    spacing = np.array([1.0, 1.0, 2.5])
    rng = np.random.default_rng(2)
    blob = ndimage.gaussian_filter(rng.random((30, 30, 14)), 2.0) > 0.5
    for radius in (1.0, 2.6, 3.0):
        half = np.floor(radius / spacing + 1e-9).astype(int)
        grid = np.meshgrid(*[np.arange(-h, h + 1) * s for h, s in zip(half, spacing,
                                                                      strict=True)],
                           indexing="ij")
        element = sum(g**2 for g in grid) <= radius**2 + 1e-9  # a ball in mm
        pad = half.max() + 2
        for operation, reference in (("closing", ndimage.binary_closing),
                                     ("opening", ndimage.binary_opening)):
            expected = reference(np.pad(blob, pad), element)[pad:-pad, pad:-pad, pad:-pad]
            assert (morphology(blob, spacing, radius, operation) == expected).all()


def test_fast_distances_and_fills_equal_scipys():
    """The edt package's distances and the one-labelling fill against scipy's own, on blobs
    with cavities and thin parts on an anisotropic and an oblique-like grid."""
    from scipy import ndimage

    from bladder4d.mesh.surface import holes_filled
    from bladder4d.mesh.topology import distances_inside

    rng = np.random.default_rng(5)
    for shape, spacing, level in (((40, 36, 16), (1.0, 1.0, 2.5), 0.5),
                                  ((30, 34, 20), (1.2, 1.2, 3.0), 0.45),
                                  ((25, 25, 25), (0.8, 1.0, 1.3), 0.55)):
        blob = ndimage.gaussian_filter(rng.random(shape), 1.5) > level
        cavities = blob & (rng.random(shape) > 0.02)  # single-voxel holes inside
        expected = ndimage.distance_transform_edt(cavities, sampling=spacing)
        assert np.abs(distances_inside(cavities, np.array(spacing)) - expected).max() < 1e-5
        assert (holes_filled(cavities) == ndimage.binary_fill_holes(cavities)).all()
        assert (holes_filled(cavities) ^ cavities).any()  # there were holes to fill


def test_the_frog_heart_meshes_after_the_repair(tmp_path):
    import nibabel as nib

    from tests.conftest import shared_file

    img = nib.load(str(shared_file("frog/frog_labels.nii.gz")))
    heart = np.asarray(img.dataobj)[210:310, 180:275, 45:95] == 6
    affine = img.affine.copy()
    affine[:3, 3] = affine[:3, :3] @ np.array([210.0, 180.0, 45.0])
    nib.save(nib.Nifti1Image(heart.astype(np.uint8), affine), str(tmp_path / "heart.nii.gz"))
    cfg = config.load()
    pipeline.mesh_stage(tmp_path / "heart.nii.gz", tmp_path / "mesh.h5", cfg, 0, None, None)
    stored = read_stage(tmp_path / "mesh.h5", "mesh")
    quality = json.loads(stored.attrs["quality"])
    assert quality["topology_repair"]["euler_before"] < 2
    assert quality["euler_characteristic"] == 2 and quality["closed_manifold"]
    assert quality["surface_distance_mean_mm"] <= 0.5


FROG_SOFT_ORGANS = {"brain": 2, "duodenum": 3, "eye white": 5, "heart": 6, "ileum": 7,
                    "kidney": 8, "large intestine": 9, "liver": 10, "lung": 11, "spleen": 14,
                    "stomach": 15}


@pytest.fixture(scope="module")
def frog_labels():
    img = nib.load(str(shared_file("frog/frog_labels.nii.gz")))
    return np.asarray(img.dataobj), np.asarray(img.affine, dtype=np.float64)


def test_a_vessel_tree_too_thin_for_the_count_asked_says_to_ask_for_more(frog_labels):
    """The frog's blood vessels (label 1): branches thinner than the edges of 342 vertices,
    which no extraction up to 3x that count carries; the error says what to change."""
    labels, affine = frog_labels
    with pytest.raises(BadInput, match=r"3x the 342 vertices asked for: parts of the surface "
                                       r"thinner than an edge .* need more vertices"):
        mesh_mask(labels == 1, affine, vertices=342)


@pytest.mark.slow
@pytest.mark.parametrize("organ", FROG_SOFT_ORGANS)
def test_every_soft_frog_organ_meshes_on_its_grid_and_on_oblique_thick_slices(
        organ, frog_labels, tmp_path):
    from scripts.bench_mesh import organ_images

    labels, affine = frog_labels
    for mask, grid in organ_images(labels, affine, FROG_SOFT_ORGANS[organ]):
        nib.save(nib.Nifti1Image(mask.astype(np.uint8), grid), str(tmp_path / "o.nii.gz"))
        mesh, record, seq = pipeline.mesh_from(tmp_path / "o.nii.gz", config.load())
        assert mesh.faces.shape[1] == 4 and mesh.is_closed_manifold
        assert mesh.euler_characteristic == record["expected_euler_characteristic"]
        assert mesh.signed_volume > 0
        assert (mesh.valence > 2).all()
        assert record["surface_distance_mean_mm"] <= 0.5 * seq.spacing.min()
        # and the organ's surface from the mesh: 95 % of it within an edge
        assert record["surface_to_mesh_p95_mm"] <= record["mean_edge_mm"]


def test_a_thin_loop_handle_is_cut_and_a_later_frame_gets_the_same_cut():
    from bladder4d.mesh.topology import organ_solid, repaired_as

    options = {"smoothing_mm": 0.5, "vertices": 342}
    # a thin loop handle outside a ball: an opening cuts it away, a closing cannot fill it
    g = np.indices((56, 56, 56)).astype(float) - 27.5
    loop = (np.sqrt((g[0] - 12) ** 2 + g[1] ** 2) - 12) ** 2 + g[2] ** 2 <= 2.0**2
    handled = (np.sqrt((g**2).sum(0)) <= 10) | loop
    assert _euler(handled) == 0
    cut, record = organ_solid(handled, np.eye(4), topology="sphere", **options)
    assert record["operation"] == "opening" and (cut & ~handled).sum() == 0
    assert _euler(cut) == 2
    later, changed = repaired_as(handled, np.eye(4), (record["operation"], record["radius_mm"]))
    assert (later == cut).all() and changed == record["voxels_changed"]
    # no repair: the frame as it is, its largest component
    kept, changed = repaired_as(handled, np.eye(4), ("none", 0.0))
    assert (kept == handled).all() and changed == 0


def test_every_frame_gets_the_reference_frames_repair_needed_or_not():
    """A frame with no handle still gets the reference frame's closing (so that all targets
    are processed alike), and a frame with a handle that closing leaves keeps it."""
    from bladder4d.mesh.topology import organ_solid, repaired_as
    from tests.conftest import ball

    organ = ball(40, 14.0)
    organ[19:21, 19:21, 30:] = False  # a narrow well: genus 0, but a closing fills it
    assert _euler(organ) == 2
    solid, record = organ_solid(organ, np.eye(4), topology="sphere", smoothing_mm=0.5,
                                vertices=342)
    assert record["voxels_changed"] == 0 and (solid == organ).all()
    solid, changed = repaired_as(organ, np.eye(4), ("closing", 2.0))
    assert changed == int((solid ^ organ).sum()) > 0
    assert solid[19:21, 19:21, 30:33].all()  # the well is filled as the reference's was
    tunnel = ball(40, 14.0)
    tunnel[19:21, 19:21, :] = False
    solid, changed = repaired_as(tunnel, np.eye(4), ("closing", 0.5))  # too small to fill it
    assert _euler(solid) == 0 and (solid == tunnel).all() and changed == 0


def test_tracked_contours_are_smoothed_per_axis_up_to_a_share_of_the_attachment():
    from bladder4d.tracking.sequence import SMOOTHING_PER_WIDTH, contour_smoothing

    sigma = contour_smoothing(np.array([1.0, 1.0, 3.0]), voxels=0.75, attachment_width_mm=4.0)
    assert np.allclose(sigma * [1.0, 1.0, 3.0], [0.75, 0.75, SMOOTHING_PER_WIDTH * 4.0])
    small = contour_smoothing(np.array([1.0, 1.0, 1.0]), voxels=0.75, attachment_width_mm=2.0)
    assert np.allclose(small, SMOOTHING_PER_WIDTH * 2.0)


def test_depth_below_surface_equal_and_unequal_voxel_sides():
    """On equal voxel sides the depth is the distance to the nearest outside centre less half
    a step in every direction (the fast path); on unequal sides half a step along the
    direction to it: half a slice straight across thick slices, half a pixel in plane."""
    from scipy import ndimage

    from bladder4d.mesh.surface import depth_below_surface

    rng = np.random.default_rng(9)
    blob = ndimage.gaussian_filter(rng.random((30, 28, 26)), 1.5) > 0.5
    blob[0] = True  # touching the grid's face: beyond it is outside
    for side in (1.0, 0.7):
        expected = np.where(blob, ndimage.distance_transform_edt(
            np.pad(blob, 1), sampling=side)[1:-1, 1:-1, 1:-1] - 0.5 * side, 0.0)
        assert np.abs(depth_below_surface(blob, np.full(3, side)) - expected).max() < 1e-5
    slab = np.zeros((17, 17, 9), dtype=bool)
    slab[2:15, 2:15, 2:7] = True
    depth = depth_below_surface(slab, np.array([1.0, 1.0, 3.0]))
    assert depth[8, 8, 2] == pytest.approx(1.5)   # one slice in: 3 mm less half a slice
    assert depth[2, 8, 4] == pytest.approx(0.5)   # one pixel in: 1 mm less half a pixel


def test_distinct_values_are_counted_as_numpy_counts_them():
    from bladder4d.geometry import count_distinct

    rng = np.random.default_rng(2)
    for size, high in ((0, 5), (1, 5), (1000, 30), (5000, 10**12)):
        keys = rng.integers(0, high, size=size)
        assert count_distinct(keys) == len(np.unique(keys))


def test_the_finer_grids_read_the_exact_depth_only_where_the_interpolation_needs_it():
    """The finer grid from the depth at the voxels whose value the interpolation reads equals
    the one from the full depth fields (two exact distance transforms) on thick and doubly
    thick slices; on 1 x 1 x 3 mm voxels, where centres across the slices and in plane can be
    equally near, the depth is the smallest that the equidistant nearest centres give."""
    from scipy import ndimage

    from bladder4d.mesh import surface
    from bladder4d.mesh.surface import (
        _linear_along,
        _signed_depth_where_interpolated,
        bounding_box,
        depth_below_surface,
        finer_grid,
        finer_split,
    )

    rng = np.random.default_rng(4)
    field = ndimage.gaussian_filter(rng.random((34, 30, 26)), 2.5)
    blob = field > np.quantile(field, 0.6)
    turn = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    for sides in ((0.9, 0.9, 4.0), (0.8, 0.8, 5.0), (1.2, 2.9, 3.7)):
        affine = np.eye(4)
        affine[:3, :3] = turn * sides
        fine, fine_affine = finer_grid(blob, affine)
        spacing = np.array(sides)
        split = finer_split(spacing, 2.0)
        part = blob[bounding_box(blob, pad=2)]
        full = depth_below_surface(part, spacing) - depth_below_surface(~part, spacing)
        for axis in np.nonzero(split > 1)[0]:
            full = _linear_along(full, int(axis), int(split[axis]))
        assert fine.shape == full.shape and (fine == (full > 0)).all()
        assert abs(fine.sum() * abs(np.linalg.det(fine_affine[:3, :3]))
                   - blob.sum() * np.prod(sides)) < 0.05 * blob.sum() * np.prod(sides)
    # the feature's working lattice reads it the same way: equal to the full fields' result
    # on merged (by whole and fractional steps) and split axes
    for sides, voxel in (((0.8, 0.8, 5.0), 1.7), ((0.5, 0.5, 0.5), 1.0), ((1.0, 1.0, 2.5), 0.9)):
        affine = np.eye(4)
        affine[:3, :3] = turn * sides
        quick = surface.resampled_grid(blob, affine, voxel_mm=voxel)
        with pytest.MonkeyPatch.context() as patch:
            patch.setattr(surface, "_signed_depth_where_interpolated",
                          lambda part, spacing, axes: surface.signed_depth(part, spacing))
            full = surface.resampled_grid(blob, affine, voxel_mm=voxel)
        assert (quick[0] == full[0]).all() and np.allclose(quick[1], full[1])
    spacing = np.array([1.0, 1.0, 3.0])
    part = np.pad(blob[:16, :14, :12], 2)
    signed = _signed_depth_where_interpolated(part, spacing, np.array([False, False, True]))
    read = np.argwhere(np.abs(signed) != 1.0)
    assert len(read) > 100
    everywhere = np.argwhere(np.ones(part.shape, dtype=bool))
    for voxel in read[::7]:
        offsets = everywhere[part[tuple(everywhere.T)] != part[tuple(voxel)]] - voxel
        dist = np.sqrt(((offsets * spacing) ** 2).sum(1))
        tied = offsets[dist < dist.min() + 1e-9]
        expected = min(dist.min() * (1 - 0.5 / np.sqrt((t**2).sum())) for t in tied)
        assert abs(signed[tuple(voxel)]) == pytest.approx(expected, abs=1e-9)
        assert (signed[tuple(voxel)] > 0) == part[tuple(voxel)]


def test_marching_cubes_keeps_its_degenerate_triangles_out_on_every_field():
    """The surface equals skimage's with degenerate triangles removed: on a smooth field (no
    voxel at the level itself, where none can arise, so the removal is skipped) and on a
    field with voxels exactly at the level (where it is run)."""
    from scipy import ndimage
    from skimage.measure import marching_cubes

    from bladder4d.geometry import signed_volume
    from bladder4d.mesh.surface import solid_surface

    rng = np.random.default_rng(2)
    smooth = ndimage.gaussian_filter((rng.random((24, 22, 20)) > 0.5).astype(np.float32), 2.0)
    smooth = (smooth - smooth.min()) / (smooth.max() - smooth.min())
    stepped = np.round(smooth * 4) / 4  # a quarter of its voxels or so exactly at 0.5
    assert not (smooth == 0.5).any() and (stepped == 0.5).sum() > 100
    for field in (smooth, stepped):
        padded = np.pad(field.astype(np.float32), 2)  # solid_surface's pad without smoothing
        expected_v, expected_f, *_ = marching_cubes(padded, 0.5, allow_degenerate=False)
        if field is stepped:  # there are some to remove
            assert len(marching_cubes(padded, 0.5, allow_degenerate=True)[1]) > len(expected_f)
        verts, faces = solid_surface(field, np.eye(4))
        assert len(verts) == len(expected_v) and len(faces) == len(expected_f)
        corners = verts[faces]
        areas = np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0],
                                        corners[:, 2] - corners[:, 0]), axis=1)
        assert areas.min() > 0
        assert abs(signed_volume(verts, faces)) > 0
