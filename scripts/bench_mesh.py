"""Mesh stage timing: an organ-like ellipsoid on a 128^3 grid -> 342-vertex pure-quad mesh.

    python scripts/bench_mesh.py
Prints one line: grid, vertices, seconds (marching cubes + Instant Meshes + cleanup).
"""

import time

import numpy as np

from bladder4d.mesh import mask_surface, quad_remesh


def main() -> None:
    n = 128
    g = np.indices((n, n, n)).astype(float) - (n - 1) / 2
    mask = (g[0] / 45) ** 2 + (g[1] / 35) ** 2 + (g[2] / 28) ** 2 <= 1
    times = []
    for _ in range(3):
        start = time.perf_counter()
        v, f = mask_surface(mask, np.eye(4), 0.5)
        mesh, record = quad_remesh(v, f, vertices=342)
        times.append(time.perf_counter() - start)
    print(f"mesh  grid={n}^3  vertices={len(mesh.vertices)}  quads={len(mesh.faces)}  "
          f"seconds={min(times):.2f} (best of 3)  distance_mean_mm="
          f"{record['surface_distance_mean_mm']:.3f}")


if __name__ == "__main__":
    main()
