"""Organ surface -> regular pure-quad mesh (marching cubes, Instant Meshes, cleanup)."""

from bladder4d.mesh.meshfile import load_mesh_file
from bladder4d.mesh.quadmesh import QuadMesh, inverted_faces, vertex_areas, vertex_normals
from bladder4d.mesh.remesh import quad_remesh, quality
from bladder4d.mesh.surface import largest_component, mask_surface

__all__ = [
    "QuadMesh",
    "inverted_faces",
    "largest_component",
    "load_mesh_file",
    "mask_surface",
    "quad_remesh",
    "quality",
    "vertex_areas",
    "vertex_normals",
]
