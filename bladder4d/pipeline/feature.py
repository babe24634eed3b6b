"""The feature stage: shape features at the tracked vertices of every frame -> features.h5."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from bladder4d.errors import BadInput
from bladder4d.geometry import TriangleSurface
from bladder4d.io import open_sequence, read_stage, write_stage
from bladder4d.io.nifti import frame_range
from bladder4d.mesh import QuadMesh
from bladder4d.mesh.surface import largest_component, solid_surface
from bladder4d.pipeline.common import check_outputs, frame_times, progress_bar
from bladder4d.pipeline.mesh import read_mesh


def feature_stage(source: Path, output: Path, config: dict, track_path: Path | None,
                  mesh_path: Path | None, points_path: Path | None, frames_text: str | None,
                  label: int | None, device: str = "cpu", progress: bool = True) -> dict:
    from bladder4d.config import feature_options
    from bladder4d.features import covariance_features, geodesic_field, strain

    started = time.perf_counter()
    check_outputs([output], [source, track_path, mesh_path, points_path])
    seq = open_sequence(source, label=label, threshold=config["input"]["threshold"])
    faces = None
    if track_path is not None:
        tr = read_stage(track_path, "track")
        traj, frame_ids, faces = tr["trajectories"], tr["frames"].astype(int), tr["faces"]
        if tuple(tr["grid_shape"]) != seq.shape or not np.allclose(tr["affine"], seq.affine,
                                                                   atol=1e-4):
            raise BadInput(f"{track_path}: made from another sequence (grid or affine differs "
                           f"from {source})")
        if frame_ids.max() >= seq.n_frames:
            raise BadInput(f"{track_path}: tracks frame {frame_ids.max()}, {source} has "
                           f"{seq.n_frames} frames")
    elif mesh_path is not None or points_path is not None:
        if points_path is not None:
            pts = np.loadtxt(points_path, delimiter="," if str(points_path).endswith(".csv")
                             else None, ndmin=2)
            if pts.shape[1] != 3:
                raise BadInput(f"{points_path}: expected 3 columns x y z (mm)")
        else:
            mesh = read_mesh(mesh_path)
            pts, faces = mesh.vertices, mesh.faces
        traj, frame_ids = pts[None], np.array([0])
    else:
        raise BadInput("give -t track.h5, or -m mesh.h5 / --points FILE for a single shape")
    selected = frame_range(frames_text, len(frame_ids))
    traj, frame_ids = traj[list(selected)], frame_ids[list(selected)]
    reference = QuadMesh(traj[0], faces) if faces is not None else None
    out: dict[str, list] = {}
    bar = progress_bar(len(frame_ids), "feature", progress)
    field = None
    try:
        for i, t in enumerate(frame_ids):
            name = f"{source} frame {t}"
            mask = seq.frame(int(t))
            if i == 0:  # points of another sequence show at the first frame
                mask = largest_component(mask, name)  # cleaned (and warned) once, for both
                surface = TriangleSurface(*solid_surface(mask, seq.affine))
                far = surface.distance(traj[i]).mean()
                if far > 2 * seq.spacing.max():
                    raise BadInput(f"frame {t}: the points are {far:.1f} mm from the surface "
                                   "on average: made from another sequence?")
            # warm start: the previous frame's Laplace solution is the initial guess
            field = geodesic_field(mask, seq.affine, **feature_options(config), name=name,
                                   device=device, previous=field)
            values = field.sample(traj[i])
            values.update({f"covariance/{k}": v for k, v in
                           covariance_features(traj[i], config["feature"]["knn"]).items()})
            if reference is not None:
                values.update(strain(reference, traj[i]))
            values["radius"] = field.radius
            for key, value in field.diagnostics.items():
                if not isinstance(value, list):
                    values[f"diagnostics/{key}"] = value
            for key, value in values.items():
                out.setdefault(key, []).append(value)
            bar.update(1)
            bar.set_postfix(frame=int(t), f_mean=f"{values['geodesic'].mean():.3f}")
    finally:
        bar.close()
    data = {k: np.asarray(v, dtype=np.float64) for k, v in out.items()}
    data["frames"] = frame_ids
    data["vertices"] = traj
    data["time"] = frame_times(seq, frame_ids)
    if faces is not None:
        data["faces"] = faces
    sources = [source] + [p for p in (track_path, mesh_path, points_path) if p is not None]
    write_stage(output, "features", data, config=config, sources=sources)
    return {"output": str(output), "frames": len(frame_ids), "points": int(traj.shape[1]),
            "geodesic_mean": float(data["geodesic"].mean()),
            "radius_mm": float(data["radius"][0]),
            "seconds_per_frame": float(data["diagnostics/seconds"].mean()),
            "seconds": time.perf_counter() - started}
