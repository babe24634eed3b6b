"""Tracking on real organ shapes under known motions, with the peers side by side.

    python scripts/bench_track_real.py [--organs heart,liver,brain,kidney]
        [--motions still,breathing,large,contraction,twist,tilt,drift,push,stretch,random,bumps]
        [--seeds 0,1,2] [--frames 5] [--threads 2] [--config FILE] [--grid G [--own-grid]]
        [--grid-offsets 0,0.25,0.5] [--jitter MM] [--period P]
        [--ants ~/ants-env/bin/python] [--ants-runs 3] [--ants-frames peak|all]
        [--deformetrica ~/dfca-env/bin/python] [--effects] [--true-affine]

Each organ of the frog label map (../shared/data/frog, 1 x 1 x 1.5 mm) is cleaned (largest
component, topology repair as `bladder4d mesh` does it) and moved by each preset of `bladder4d
phantom --from` (bladder4d.phantom.MOTIONS; still frames, breathing-like anisotropic scaling
with a local push, large motion with rigid drift, a -50 % volume change, a twist, breathing
with a rigid 12-degree tilt, the large motion's rigid drift alone, breathing's push alone and
its stretch alone, and a random motion drawn from each of --seeds: every part's axis,
place and amount drawn afresh, a motion that no default was chosen on; `bumps`, a few local
pushes at random places in random directions, from each seed too), rasterised on a
grid of the organ's own: flipped, anisotropic, oblique (or, with --grid, one grid for all:
thick oblique slices of 4 or 5 mm, or turned isotropic 1 mm voxels; with --own-grid the organ is
a mask of that grid first and moves on it, as a user's mask on its own slices does in `phantom
--from`). The cycle's peak is the last frame (period 2 (frames - 1); with --period P, cycles of
P frames, the peak the first frame of largest true motion); `still` uses 3 frames. Organs:
heart, liver, kidney and brain (defaults chosen on them with the eye, ileum, large intestine,
lung and spleen), stomach (a wall around its lumen: tracked as the organ it bounds, its lumen
filled); sphere and ellipsoid: the bladder-like synthetic shapes of ../shared/data/dynpelvis
(289 and 65 mL, 1 mm), held out of every choice. Also held out: two genus-1 shapes kept genus 1
(`mesh.topology = "auto"`), the frog's duodenum (a loop, label 3) and the dynPelvis torus (44
mL), the Stanford bunny (../shared/data/meshes, scaled to 75 mm, capped and voxelised at 1
mm as `bladder4d mesh` reads a surface file), the frog's eye retina (`retina`, label 4, a wall
filled as the eye it bounds) and the other one of its paired organs (`lung2`, `eye2`,
`retina2`: the second-largest part of the label).

Printed per organ and motion: the worst-frame mean and the max vertex error against the
truth (mm), the mean contour error of the worst frame, seconds per frame (track stage: the
median over frames 2.., as in a long run; frame 1, which also pays a one-off import, is
printed in the row's comment, with the worst-frame error of the affine start alone (each
frame's affine start applied to frame 0's vertices: what the LDDMM step adds to it or takes
from it) and of each frame's registration before the smoothing over time
(`track.temporal_smoothing`), and the vertex error's parts across and along the true
surface, ours at the worst frame and ANTs' at the peak), and the no-motion error (frame 0's
vertices left in place) at the peak. With
--ants / --deformetrica (their own virtual environments, ../shared/peers), the same mesh
vertices are carried by ANTs SyN and by Deformetrica (the authors' settings, kernel width 8,
15 time points, PointCloud on at most 4000 boundary voxel centres) on the pair 0 -> peak, scored
against the same truth, with their seconds per pair (with --ants-frames all, ANTs registers
0 -> t for every frame t and is scored by its worst frame, as ours is). ANTs' affine stage
samples the images at random, so that its figures move between runs: with --ants-runs K its
median run of K is printed, with the range of the K means in brackets. With --jitter, every
frame (frame 0, which the mesh is made from, included) carries segmentation noise, which the
truth does not: the still frames then differ, and the peers run on them too. With
--grid-offsets, each organ and motion is run again on the frames' lattice moved by each of
those fractions of a voxel along every axis (`phantom --grid-offset`): on thick slices, where
the slices fall on the organ changes what they show of it; a summary line then gives the
median and range over the offsets. With --effects, what the tracking error does to the
results at the peak (`bladder4d score --features`): the strain error relative to the true
strain (mean |E - E*| / mean |E*|, ours and ANTs'), and the geodesic feature read at our
tracked vertices against at the true ones, as the mean relative error over the true change
since frame 0, with the correlation drop 1 - r from frame 0 that `correlate` reports, ours /
the truth's. With --true-affine, each case is tracked once more with the truth's affine part
(the motion's linear map and drift, without its push or twist) in place of each frame's
affine start, its registrations' worst-frame error given in the row's comment: how much of
the error is the split between the affine and the rest, which the frames of a small organ
do not settle.
"""

import argparse
import importlib
import os
import subprocess
import tempfile
import time
from pathlib import Path

import nibabel as nib
import numpy as np
import torch
from scipy import ndimage

from bladder4d import config, phantom, pipeline
from bladder4d.analysis.known_motion import (
    across_and_along,
    affine_start_positions,
    map_errors,
    relative,
    strain_errors,
)
from bladder4d.config import feature_options
from bladder4d.features import geodesic_field, working_voxel
from bladder4d.geometry import rotation
from bladder4d.io import open_sequence, read_stage, write_stage
from bladder4d.mesh import QuadMesh
from bladder4d.mesh.meshfile import load_mesh_file, surface_voxels
from bladder4d.mesh.surface import boundary_voxel_centres, bounding_box, holes_filled
from bladder4d.mesh.topology import organ_solid
from bladder4d.tracking.sequence import track_frames

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "frog"
# the presets drawn from a seed: one row a seed (--seeds)
DRAWN = ("random", "bumps")
# the paper authors' bladder-like synthetic shapes (../shared/data/dynpelvis, 1 mm)
DYNPELVIS = {"sphere": "sphere_example.nii.gz", "ellipsoid": "ellipsoid_example.nii.gz",
             "torus": "torus2.nii.gz"}
# held-out shapes with a handle: meshed and tracked with it
GENUS_ONE = {"duodenum", "torus"}
# a scanned surface (metres), scaled to an organ's size in mm
BUNNY = DATA.parent / "meshes" / "stanford_bunny.ply"
BUNNY_MM = 500.0
ORGANS = {"heart": 6, "liver": 10, "stomach": 15, "kidney": 8, "spleen": 14, "brain": 2,
          "eye": 5, "ileum": 7, "intestine": 9, "lung": 11, "duodenum": 3, "retina": 4}
# held out too: the other one of a paired organ (the second-largest part of its label), a
# real shape of its own that no choice was made on
SECOND = {"lung2": 11, "eye2": 5, "retina2": 4}


def lattice(kind: str) -> np.ndarray:
    """Voxel axes (4, 4) of a benchmark grid (the origin is set by the crop)."""
    out = np.eye(4)
    if kind == "flipped 1x1x1.5":
        out[:3, :3] = np.diag([-1.0, 1.0, 1.5])
    elif kind == "oblique 1.2x1.2x3":
        out[:3, :3] = rotation([1, 1, 0], 25) @ np.diag([1.2, 1.2, 3.0])
    elif kind == "flipped 1x1x2.5":
        out[:3, :3] = np.diag([1.0, -1.0, 2.5])
    elif kind == "oblique 0.9x0.9x4":
        out[:3, :3] = rotation([0.3, -1, 0.5], 35) @ np.diag([0.9, 0.9, 4.0])
    elif kind == "oblique 0.8x0.8x5":
        out[:3, :3] = rotation([1, -0.5, 0.2], 50) @ np.diag([0.8, 0.8, 5.0])
    elif kind == "oblique 1x1x8":  # a cine's thick slices
        out[:3, :3] = rotation([0.4, 1, -0.3], 20) @ np.diag([1.0, 1.0, 8.0])
    elif kind == "native 1x1x1.5":
        out[:3, :3] = np.diag([1.0, 1.0, 1.5])
    elif kind == "aligned 1x1x3":
        out[:3, :3] = np.diag([1.0, 1.0, 3.0])
    elif kind == "oblique 1x1x1":  # the isotropic 1 mm of a 3D dynamic sequence, turned
        out[:3, :3] = rotation([1, 0.5, -0.3], 30)
    else:
        known = sorted({*GRIDS.values(), "oblique 0.9x0.9x4", "oblique 0.8x0.8x5",
                        "oblique 1x1x8", "aligned 1x1x3", "oblique 1x1x1"})
        raise SystemExit(f"unknown grid {kind!r}: one of {', '.join(known)}")
    return out


GRIDS = {"heart": "flipped 1x1x1.5", "liver": "native 1x1x1.5", "brain": "oblique 1.2x1.2x3",
         "kidney": "flipped 1x1x2.5", "spleen": "oblique 1.2x1.2x3",
         "stomach": "oblique 1.2x1.2x3", "eye": "oblique 1.2x1.2x3",
         "ileum": "flipped 1x1x2.5", "intestine": "oblique 1.2x1.2x3", "lung": "flipped 1x1x1.5",
         "sphere": "oblique 1.2x1.2x3", "ellipsoid": "oblique 1.2x1.2x3",
         "duodenum": "oblique 0.9x0.9x4", "torus": "flipped 1x1x2.5",
         "bunny": "oblique 1.2x1.2x3", "retina": "oblique 0.9x0.9x4",
         "retina2": "flipped 1x1x2.5", "lung2": "oblique 0.9x0.9x4",
         "eye2": "flipped 1x1x2.5"}


def bunny_mask() -> tuple[np.ndarray, np.ndarray]:
    """The bunny's capped scan, scaled to mm, voxelised at 1 mm: a mask and its affine."""
    vertices, faces = load_mesh_file(BUNNY)
    shell, affine = surface_voxels(vertices * BUNNY_MM, faces, pitch=1.0, pad=4)
    return holes_filled(shell), affine


def frog_labels(needed_by: str) -> tuple[np.ndarray, np.ndarray]:
    """The frog label map and its (4, 4) voxel -> mm affine; exits with one line saying that
    ``needed_by`` needs ../shared/data/frog where it is absent."""
    if not DATA.exists():
        raise SystemExit(f"{DATA} not found: {needed_by} needs ../shared/data/frog")
    image = nib.load(str(DATA / "frog_labels.nii.gz"))
    return np.asarray(image.dataobj), np.asarray(image.affine, dtype=np.float64)


def organ_mask(labels: np.ndarray, affine: np.ndarray, label: int | str, cfg: dict,
               topology: str = "sphere", part: int = 0):
    """The organ (a frog label, a dynPelvis file name, or "bunny") cleaned to ``topology``
    (genus 0 by default) and cropped; ``part`` 1: the second-largest part of a frog label."""
    m = cfg["mesh"]
    if part:
        parts, _ = ndimage.label(labels == label)
        sizes = np.bincount(parts.ravel())
        sizes[0] = 0
        mask = parts == np.argsort(sizes)[::-1][part]
    elif label == "bunny":
        mask, affine = bunny_mask()
    elif isinstance(label, str):
        img = nib.load(str(DATA.parent / "dynpelvis" / label))
        mask, affine = np.asarray(img.dataobj) > 0.5, np.asarray(img.affine, dtype=np.float64)
    else:
        mask = labels == label
    solid, _ = organ_solid(mask, affine, smoothing_mm=m["smoothing"],
                           topology=topology, vertices=m["vertices"],
                           name=label if isinstance(label, str) else f"label {label}")
    box = bounding_box(solid, pad=2)
    crop = affine.copy()
    crop[:3, 3] = affine[:3, :3] @ np.array([b.start for b in box]) + affine[:3, 3]
    return solid[box], crop


def subsample(points: np.ndarray, n: int) -> np.ndarray:
    """At most ``n`` of ``points`` (P, 3), a fixed random subset."""
    if len(points) <= n:
        return points
    return points[np.random.default_rng(0).choice(len(points), n, replace=False)]


def run_peer(python: str, script: str, arrays: dict, tmp: Path, threads: int):
    np.savez(tmp / "peer_in.npz", **arrays)
    env = dict(os.environ, OMP_NUM_THREADS=str(threads),
               ITK_GLOBAL_DEFAULT_NUMBER_OF_THREADS=str(threads))
    subprocess.run([python, str(Path(__file__).with_name(script)), str(tmp / "peer_in.npz"),
                    str(tmp / "peer_out.npz")], check=True, env=env, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL)
    out = np.load(tmp / "peer_out.npz")
    return out["tracked"], out["seconds"]  # (K, N, 3) mm and (K,) s, one row per target


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--organs", default="heart,liver,brain,kidney")
    ap.add_argument("--motions", default=",".join(phantom.MOTIONS))
    ap.add_argument("--seeds", default="0",
                    help="seeds of the drawn motions, each its own row (--motions random,bumps)")
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--grid", default=None,
                    help="one grid for every organ instead of its own, e.g. 'oblique "
                         "0.9x0.9x4' or 'oblique 0.8x0.8x5' (thick slices), or 'oblique "
                         "1x1x1' (the isotropic 1 mm of a 3D dynamic sequence, turned)")
    ap.add_argument("--own-grid", action="store_true",
                    help="rasterise each organ on the grid first and move it there, as "
                         "`phantom --from` moves a user's mask on its own slices (with --grid "
                         "'aligned 1x1x3': a mask on 3 mm slices)")
    ap.add_argument("--grid-offsets", default="0",
                    help="fractions of a voxel to move the frames' lattice by along every axis, "
                         "one run each (e.g. 0,0.25,0.5,0.75)")
    ap.add_argument("--jitter", type=float, default=0.0,
                    help="segmentation noise: each frame's boundary moved by a smooth random "
                         "offset of this rms, mm (`phantom --jitter`; correlation length 5 mm)")
    ap.add_argument("--period", type=int, default=0,
                    help="frames a motion cycle (0: 2 (frames - 1), the peak the last frame); "
                         "e.g. --frames 41 --period 20: two cycles, as a long sequence has")
    ap.add_argument("--config", default=None)
    ap.add_argument("--ants", default=None, help="python of ANTs' venv (antspyx)")
    ap.add_argument("--ants-runs", type=int, default=1,
                    help="runs of ANTs per pair: its affine stage samples the images at random "
                         "(a figure moves by up to a quarter between runs), so several runs give "
                         "its median, printed with the range")
    ap.add_argument("--ants-frames", choices=("peak", "all"), default="peak",
                    help="the pairs ANTs registers: 0 -> peak, or 0 -> t for every frame t, "
                         "scored as ours are, by the worst frame's mean (its median run by that)")
    ap.add_argument("--deformetrica", default=None, help="python of Deformetrica's venv")
    ap.add_argument("--effects", action="store_true",
                    help="what the tracking error does to the strain and the feature at the "
                         "peak (ours and ANTs' strain; ours' feature)")
    ap.add_argument("--deformetrica-points", type=int, default=4000,
                    help="boundary voxel centres given to Deformetrica, at most (random "
                         "subset; all of a liver's take it minutes per pair)")
    ap.add_argument("--true-affine", action="store_true",
                    help="also track each case with the truth's affine part in place of the "
                         "affine start (in the row's comment)")
    args = ap.parse_args()
    offsets = [float(v) for v in args.grid_offsets.split(",")]
    labels, affine = frog_labels("the benchmark")
    torch.set_num_threads(args.threads)
    cfg = config.load(args.config)
    ants_pairs = ("0->t, worst frame: mean / max (s a pair)" if args.ants_frames == "all"
                  else "0->peak: mean / max (s)")
    effects = (" ours: strain error / true | ANTs: strain error / true | ours: f error / true "
               "change (1 - r ours / true) |" if args.effects else "")
    print("| organ (grid) | motion | no-motion error | ours: worst-frame mean / max | ours: "
          f"contour | ours: s/frame | ANTs SyN {ants_pairs} | Deformetrica 0->peak: "
          f"mean / max (s) |{effects}")
    print("|---|---|---|---|---|---|---|---|" + "---|" * (3 if args.effects else 0))
    for organ in args.organs.split(","):
        label = ("bunny" if organ == "bunny"
                 else DYNPELVIS.get(organ) or SECOND.get(organ) or ORGANS[organ])
        mask, mask_affine = organ_mask(labels, affine, label, cfg,
                                       topology="auto" if organ in GENUS_ONE else "sphere",
                                       part=int(organ in SECOND))
        grid = args.grid or GRIDS[organ]
        if args.own_grid:  # the organ as a mask of that grid, then moved on it
            mask, mask_affine = phantom.rasterised(mask, mask_affine, lattice(grid))
        # a drawn motion once for each seed, its row named by it
        cases = [(m, seed) for m in args.motions.split(",")
                 for seed in (map(int, args.seeds.split(",")) if m in DRAWN else [0])]
        for preset, seed in cases:
            motion = f"{preset} {seed}" if preset in DRAWN else preset
            n = 3 if motion == "still" else args.frames
            known = phantom.organ_motion(mask, mask_affine, preset, n,
                                         args.period if args.period > 0 else 2 * (n - 1),
                                         seed=seed)
            # ours by its worst frame and at the peak, ANTs as its column scores it
            worst_by_offset = {"ours": [], "ours at the peak": [], "ANTs": []}
            for offset in offsets:
                frames, out_affine = phantom.moving_frames(
                    mask, mask_affine, known, grid_affine=None if args.own_grid else lattice(grid),
                    jitter_mm=args.jitter, grid_offset=offset)
                where = f"{grid}, offset {offset:g}" if len(offsets) > 1 else grid
                figures = bench_case(args, cfg, organ, motion, where, n, known, frames,
                                     out_affine)
                for who, value in figures.items():
                    worst_by_offset[who].append(value)
            if len(offsets) > 1:
                summary = "; ".join(
                    f"{who} {np.median(v):.3f} [{min(v):.3f}-{max(v):.3f}]"
                    for who, v in worst_by_offset.items() if v)
                print(f"<!-- {organ} {motion} over offsets {args.grid_offsets}, mean vertex "
                      f"error, median [range]: {summary} -->", flush=True)


def bench_case(args, cfg: dict, organ: str, motion: str, where: str, n: int, known,
               frames: np.ndarray, out_affine: np.ndarray) -> dict[str, float]:
    """One table row: ours and the peers on one sequence of known motion. Returns the mean
    vertex errors (mm) of ours by its worst frame and at the peak, and of ANTs' median run
    where it ran."""
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        nib.save(nib.Nifti1Image(frames, out_affine), str(tmp / "seq.nii.gz"))
        write_stage(tmp / "truth.h5", "phantom_truth",
                    {**known.to_arrays(), "affine": out_affine}, config={},
                    sources=[tmp / "seq.nii.gz"])
        started = time.perf_counter()
        pipeline.track_stage(tmp / "seq.nii.gz", tmp / "track.h5", cfg, None, None, None,
                             False, False)
        total = time.perf_counter() - started
        tr = read_stage(tmp / "track.h5", "track")
        traj = tr["trajectories"]
        truth = known.trajectories(traj[0])
        err = np.linalg.norm(traj - truth, axis=-1)
        worst = int(err.mean(1).argmax())
        # the first frame of largest true motion: the last one unless --period
        peak = int(np.round(np.linalg.norm(truth - truth[0], axis=-1).mean(1), 9).argmax())
        still = np.linalg.norm(truth[peak] - traj[0], axis=-1).mean()
        # per frame in a long run: frame 1 also pays a process's start-up, shown apart
        per_frame = tr["diagnostics/seconds"][1:]
        steady = float(np.median(per_frame[1:] if len(per_frame) > 1 else per_frame))
        figures = {"ours": float(err.mean(1).max()), "ours at the peak": float(err[peak].mean())}
        # the affine start alone (each frame's, on frame 0's vertices): what the LDDMM step adds
        # (a sequential track's affines chain from frame to frame: not shown)
        affine_alone = "–"
        if cfg["track"]["mode"] == "anchored":
            alone = affine_start_positions(tr["affine_start"], traj[0])
            affine_alone = f"{np.linalg.norm(alone - truth, axis=-1).mean(1).max():.3f}"
        registered = "–"  # each frame's registration, before the smoothing over time
        if "trajectories_registered" in tr.data:
            before = np.linalg.norm(tr["trajectories_registered"] - truth, axis=-1)
            registered = f"{before.mean(1).max():.3f}"
        row = (f"| {organ} ({where}) | {motion} | {still:.2f} | "
               f"{err.mean(1).max():.3f} / {err.max():.2f} | "
               f"{tr['error'][worst]:.3f} | {steady:.2f} |")
        targets = list(range(1, n)) if args.ants_frames == "all" else [peak]
        peers = {"frame_0": frames[..., 0], "targets": np.array(targets),
                 "affine": out_affine, "points": traj[0],
                 **{f"frame_{t}": frames[..., t] for t in targets}}
        peer_peak = None  # ANTs' vertices at the peak (its median run)
        for python, script, arrays in (
                (args.ants, "ants_pairs.py", peers),
                (args.deformetrica, "deformetrica_pairs.py", {
                    "source": traj[0], "kernel_width": 8.0, "time_points": 15,
                    "max_iterations": 100,
                    "target_1": subsample(boundary_voxel_centres(
                        frames[..., peak] > 0, out_affine), args.deformetrica_points)})):
            if python is None or (motion == "still" and not args.jitter):
                row += " – |"
                continue
            runs = args.ants_runs if script == "ants_pairs.py" else 1
            scored = targets if script == "ants_pairs.py" else [peak]
            results = []  # (worst-frame mean, max, mean seconds a pair, peak) of each run
            for _ in range(runs):
                moved, seconds = run_peer(python, script, arrays, tmp, args.threads)
                # the scored pairs are the last rows (Deformetrica's first is frame 0)
                moved, seconds = moved[-len(scored):], seconds[-len(scored):]
                e = np.linalg.norm(moved - truth[scored], axis=-1)  # (K, N)
                results.append((e.mean(1).max(), e.max(), float(np.mean(seconds)),
                                moved[scored.index(peak)]))
            results.sort(key=lambda r: r[:3])
            mean, most, seconds, at_peak = results[(len(results) - 1) // 2]  # the median run
            if script == "ants_pairs.py":
                figures["ANTs"] = float(mean)
                peer_peak = at_peak
            spread = (f" [{results[0][0]:.3f}-{results[-1][0]:.3f}]" if runs > 1
                      else "")
            row += f" {mean:.3f}{spread} / {most:.2f} ({seconds:.1f} s) |"
        if args.effects:
            row += effects_cells(cfg, tr["faces"], frames, out_affine, traj, truth, peak,
                                 peer_peak)
        given = ""  # the same mesh (the track holds it at frame 0) from the true affine part
        if args.true_affine and cfg["track"]["mode"] == "anchored":
            error = true_affine_error(cfg, tmp / "seq.nii.gz", QuadMesh(traj[0], tr["faces"]),
                                      known, n)
            given = f", registrations from the truth's affine part {error:.3f}"
        print(row + f"  <!-- total {total:.1f} s, frame 1 {per_frame[0]:.2f} s, "
              f"peak-frame ours {err[peak].mean():.3f}, affine start alone {affine_alone}, "
              f"registrations before the smoothing over time {registered}{given} "
              "(worst frame); across / along the surface: "
              f"{split(tr['faces'], traj[worst], truth[worst])} ours (worst frame)"
              + (f", {split(tr['faces'], peer_peak, truth[peak])} ANTs (peak)"
                 if peer_peak is not None else "") + " -->", flush=True)
    return figures


def true_affine_error(cfg: dict, sequence: Path, mesh: QuadMesh, known, n: int) -> float:
    """The worst-frame mean vertex error (mm) of the registrations of ``mesh`` (on frame 0)
    through ``sequence`` (frames 0..n-1, anchored, in this process, no smoothing over time)
    with each frame's affine start replaced by the truth's affine part: x -> L(t) (x - c) +
    c + drift(t) of the :class:`bladder4d.phantom.Motion` ``known``, its push and twist left
    to the LDDMM step. The refit that ends the affine start (``robust_affine``) is what is
    replaced, so the registrations see that affine and nothing of the fitted one."""
    register_module = importlib.import_module("bladder4d.tracking.register")
    seq = open_sequence(sequence, label=None, threshold=cfg["input"]["threshold"])
    centre = mesh.vertices.mean(0)  # the registrations' coordinates are centred on it
    frames = iter(range(1, n))  # anchored: one registration a frame, in order

    def truth_affine(source, target, params, *, radius, **_):
        t = next(frames)
        linear = known.linear[t]
        drift = known.drift[t] if known.drift is not None else np.zeros(3)
        matrix = np.eye(4)
        matrix[:3, :3] = linear
        matrix[:3, 3] = known.centre + drift - linear @ known.centre + linear @ centre - centre
        return register_module._as_params(torch.as_tensor(matrix, dtype=params.dtype), radius)

    options = config.track_options(cfg)
    options.pop("temporal_smoothing")
    options.update(affine_start=True, affine_robust=True)  # the refit is where it goes in
    fitted = register_module.robust_affine
    register_module.robust_affine = truth_affine
    try:
        state = track_frames(seq, mesh, range(n), **options).ordered()
    finally:
        register_module.robust_affine = fitted
    truth = known.trajectories(state.positions[0])
    return float(np.linalg.norm(state.positions - truth, axis=-1).mean(1).max())


def split(faces: np.ndarray, moved: np.ndarray, true: np.ndarray) -> str:
    """The mean vertex error (mm) across and along the true surface (`score`'s split)."""
    parts = across_and_along(faces, moved[None], true[None])
    return f"{parts['vertex_error_across'][0]:.3f} / {parts['vertex_error_along'][0]:.3f}"


def effects_cells(cfg: dict, faces: np.ndarray, frames: np.ndarray, affine: np.ndarray,
                  traj: np.ndarray, truth: np.ndarray, peak: int,
                  peer_peak: np.ndarray | None) -> str:
    """The --effects cells of a row: the strain error relative to the true strain at the peak
    (ours, ANTs'), and the feature's error there relative to its true change since frame 0
    with the correlation drops (ours / the truth's), on the feature stage's working grid."""
    def strain_share(moved):  # of the true strain, or the mean error itself (rigid motion)
        e = strain_errors(faces, np.stack([traj[0], moved]), truth[[0, peak]])
        share = relative(e["strain_error"], e["strain_true"])
        return f"{share:.2f}" if share is not None else f"{e['strain_error'][1]:.4f} (rigid)"

    options = feature_options(cfg)
    voxel = working_voxel(frames[..., 0] > 0, affine, radius_factor=options["radius_factor"],
                          max_cells=cfg["feature"]["max_cells"])
    f0 = geodesic_field(frames[..., 0] > 0, affine, **options,
                        working_voxel_mm=voxel).sample(traj[0])["geodesic"]
    field = geodesic_field(frames[..., peak] > 0, affine, **options, working_voxel_mm=voxel)
    maps = map_errors(np.stack([f0, field.sample(traj[peak])["geodesic"]]),
                      np.stack([f0, field.sample(truth[peak])["geodesic"]]))
    peer = strain_share(peer_peak) if peer_peak is not None else "–"
    share = relative(maps["error"][1:], maps["change_true"][1:])
    feature = (f"{share:.2f}" if share is not None
               else f"{maps['error'][1]:.4f} (no change)")
    return (f" {strain_share(traj[peak])} | {peer} | {feature} "
            f"({1 - maps['correlation_tracked'][1]:.2e} / {1 - maps['correlation_true'][1]:.2e})"
            " |")


if __name__ == "__main__":
    main()
