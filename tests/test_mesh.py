import nibabel as nib
import numpy as np
import pytest

from bladder4d import config, pipeline
from bladder4d.errors import BadInput
from bladder4d.mesh import QuadMesh, load_mesh_file, mask_surface, quad_remesh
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


def test_open_bunny_gets_a_clear_error():
    # Its base holes are wider than our morphological closing reaches (see the issue note):
    # the promise kept here is the clear one-line refusal, not a silent bad mesh.
    with pytest.raises(BadInput, match="open and its holes cannot be closed"):
        load_mesh_file(shared_file("meshes/stanford_bunny.ply"))


def test_watertight_torus_file_remeshes_with_chi_0():
    verts, tris = load_mesh_file(shared_file("meshes/torus.stl"))
    mesh, record = quad_remesh(verts, tris, vertices=342)
    assert mesh.is_closed_manifold and mesh.signed_volume > 0 and mesh.euler_characteristic == 0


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
