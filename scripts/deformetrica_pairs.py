"""Run Deformetrica 4.3 on a sequence of point sets, frame to frame (the paper's protocol).

Runs in Deformetrica's own virtual environment (see scripts/bench_track.py), not bladder4d's:

    /tmp/dfca/bin/python scripts/deformetrica_pairs.py IN.npz OUT.npz

IN.npz: ``source`` (N, 3) mm (the frame-0 mesh vertices) and ``target_<t>`` (P_t, 3) mm
contour points for t = 1..T-1, plus ``kernel_width``, ``time_points``, ``max_iterations``.
Each frame registers the previous frame's result to the next contour with the authors'
settings (Registration, PointCloud attachment, noise-std 1e-4, GradientAscent). OUT.npz:
``tracked`` (T, N, 3) and ``seconds`` (T,).
"""

import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def write_points(path: Path, points: np.ndarray) -> None:
    """Legacy ASCII VTK POLYDATA with one vertex cell per point."""
    n = len(points)
    lines = ["# vtk DataFile Version 3.0", "points", "ASCII", "DATASET POLYDATA",
             f"POINTS {n} float"]
    lines += [f"{x:.6f} {y:.6f} {z:.6f}" for x, y, z in points]
    lines += [f"VERTICES {n} {2 * n}"] + [f"1 {i}" for i in range(n)]
    path.write_text("\n".join(lines) + "\n")


def read_points(path: Path) -> np.ndarray:
    words = path.read_text().split()
    at = words.index("POINTS")
    n = int(words[at + 1])
    return np.array(words[at + 3 : at + 3 + 3 * n], dtype=float).reshape(n, 3)


def main() -> None:
    import deformetrica  # noqa: PLC0415 (only in Deformetrica's environment)

    data = np.load(sys.argv[1])
    kernel, steps, iters = (float(data["kernel_width"]), int(data["time_points"]),
                            int(data["max_iterations"]))
    targets = sorted((k for k in data.files if k.startswith("target_")),
                     key=lambda k: int(k.split("_")[1]))
    current = data["source"].astype(float)
    tracked, seconds = [current.copy()], [0.0]
    for key in targets:
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            write_points(tmp / "template.vtk", current)
            write_points(tmp / "target.vtk", data[key])
            started = time.perf_counter()
            engine = deformetrica.Deformetrica(output_dir=str(tmp / "out"), verbosity="WARNING")
            engine.estimate_registration(
                {"shape": {"deformable_object_type": "PointCloud", "kernel_type": "torch",
                           "kernel_width": kernel, "noise_std": 1e-4,
                           "filename": str(tmp / "template.vtk"),
                           "attachment_type": "PointCloud"}},
                {"dataset_filenames": [[{"shape": str(tmp / "target.vtk")}]],
                 "subject_ids": ["target"]},
                model_options={"deformation_kernel_type": "torch",
                               "deformation_kernel_width": kernel,
                               "number_of_time_points": steps, "dimension": 3},
                estimator_options={"optimization_method_type": "GradientAscent",
                                   "max_iterations": iters})
            seconds.append(time.perf_counter() - started)
            flows = sorted((tmp / "out").glob(f"*__flow__*__tp_{steps - 1}.vtk"))
            if not flows:
                raise SystemExit(f"no Deformetrica flow output for {key} in {tmp / 'out'}")
            current = read_points(flows[0])
            tracked.append(current.copy())
        print(f"deformetrica {key}: {seconds[-1]:.1f} s", file=sys.stderr, flush=True)
    np.savez(sys.argv[2], tracked=np.array(tracked), seconds=np.array(seconds))


if __name__ == "__main__":
    main()
