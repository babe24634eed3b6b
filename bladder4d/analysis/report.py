"""The one-page HTML reports: one subject (what a clinician reads first), several subjects."""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path

import numpy as np

from bladder4d import __version__
from bladder4d.analysis.correlation import AT_REST, IN_NOISE
from bladder4d.geometry import SMALL_ORGAN_VOXELS, voxels_across
from bladder4d.io import atomic_path
from bladder4d.tracking.sequence import (
    VOLUME_JUMP,
    VOLUME_SPIKE,
    contour_tolerance,
    leaves_contour,
    listed,
    volume_jumps,
)

STYLE = """body{font-family:system-ui,sans-serif;max-width:1000px;margin:2em auto;color:#222}
table{border-collapse:collapse;margin:1em 0}th,td{padding:.25em .8em;text-align:left;
border-bottom:1px solid #ddd;vertical-align:top}th{font-weight:600}
figure{margin:1.5em 0}figcaption{font-size:.9em;color:#444}img{max-width:100%}
.small{font-size:.85em;color:#555}details{margin:1em 0}pre{font-size:.8em}"""


def number(value, unit: str = "", digits: int = 3) -> str:
    """A value for people: ``None`` as a dash, floats to ``digits`` significant figures."""
    if value is None or (isinstance(value, float) and not np.isfinite(value)):
        return "–"
    if isinstance(value, (float, np.floating)):
        text = f"{value:.{digits}g}"
    else:
        text = str(value)
    return f"{text} {unit}".strip()


def _when(frames: np.ndarray, times: np.ndarray, unit: str, row: int | None) -> str:
    """The frame at ``row`` of a stage file's (T,) ``frames`` and ``times``, by its number in
    the sequence (a run of ``--frames A:B``, or with a frame left out, does not start at 0 or
    count by 1) and its time."""
    if row is None:
        return "–"
    return f"frame {int(frames[row])}" + (f" (t = {times[row]:.3g} s)" if unit == "s" else "")


def _row(frames: np.ndarray, frame: int | None) -> int | None:
    """The row of a stage file's ``frames`` that holds ``frame`` (a frame number)."""
    return None if frame is None else int(np.flatnonzero(np.asarray(frames) == frame)[0])


def _figure(png: Path, caption: str) -> str:
    data = base64.b64encode(png.read_bytes()).decode()
    return (f'<figure><img src="data:image/png;base64,{data}" alt="{html.escape(png.name)}">'
            f"<figcaption>{html.escape(caption)}</figcaption></figure>")


def _rows(rows: list[tuple[str, str]]) -> str:
    return "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(v)}</td></tr>"
                   for k, v in rows)


def _page(title: str, body: str) -> str:
    return (f'<!doctype html><html><head><meta charset="utf-8"><title>{html.escape(title)}'
            f"</title><style>{STYLE}</style></head><body>{body}"
            f'<p class="small">bladder4d {html.escape(__version__)}</p></body></html>')


def _split_text(truth_scores: dict | None) -> str:
    """The worst frame's vertex error across and along the surface, for the report's row."""
    if not truth_scores:
        return ""
    return (f" ({number(truth_scores['vertex_error_across_mm'], 'mm')} across the surface, "
            f"{number(truth_scores['vertex_error_along_mm'], 'mm')} along it)")


def _self_check_text(check: dict) -> str:
    """The report's line for `run --self-check`: the worst-frame vertex error of tracking the
    first frame's organ moved by a known motion, or why it could not be made."""
    if "error" in check:
        return f"not made: {check['error']}"
    offset = check.get("grid_offset") or 0.0
    where = (f", drawn {offset:g} of a voxel off this grid, as a scan's later frames fall on "
             "thick slices (on frame 0's own voxels tracking scores better)" if offset else "")
    return (f"frame {check['frame']} moved by the known {check['motion']} motion, "
            f"{check['frames']} frames with its peak the last{where}: worst-frame vertex error "
            f"{number(check['vertex_error_worst_frame_mean_mm'], 'mm')}"
            + _split_text(check)
            + (f"; the affine start alone "
               f"{number(check['affine_start_worst_frame_mean_mm'], 'mm')}"
               if "affine_start_worst_frame_mean_mm" in check else "")
            + f" (see self_check/{check['motion']}/correlate/report.html)")


def _strain_text(truth_scores: dict | None) -> str:
    """What the vertex error does to the strain, for the report's row (`score` has more)."""
    if not truth_scores:
        return ""
    share = truth_scores["strain_error_relative"]
    if share is not None:
        return (f"; the strain from the tracked vertices off by {number(100 * share, '%')} "
                "of the true strain (`bladder4d score` also for the feature)")
    return (f"; a rigid motion, with no true strain: the tracked vertices' strain off by "
            f"{number(truth_scores['strain_error_mean'], digits=2)} on average")


def write_report(path: Path, stage, summary: dict, figures: list[tuple[Path, str]],
                 times: np.ndarray, unit: str, correlation: np.ndarray,
                 truth_error: np.ndarray | None = None,
                 truth_scores: dict | None = None) -> Path:
    """One subject: the summary with units, tracking and mesh quality, the figures with
    captions, a per-frame table, links to the data files and the parameters (folded)."""
    data = stage.data
    frames = stage["frames"]
    phases = summary["phases"]  # frame numbers
    volume = data.get("mask_volume")
    error = data.get("track_error")
    rows = [("Input", str(stage.path)),
            ("Frames", f"{summary['frames']}" + (f", {times[-1] - times[0]:.3g} s"
                                                 if unit == "s" and len(times) > 1 else
                                                 " (the header gives no frame interval)"
                                                 if unit != "s" else "")),
            ("Mesh vertices", str(summary["vertices"])),
            (f"Lowest correlation of the {summary['feature']} feature",
             f"r = {number(summary['min_correlation'], digits=4)} at "
             f"{_when(frames, times, unit, _row(frames, summary['min_correlation_frame']))}")]
    phase_text = "; ".join(f"{name}: {_when(frames, times, unit, _row(frames, t))}"
                           for name, t in phases.items())
    left_out = summary.get("phases_left_out") or {}
    at_rest = [name for name, why in left_out.items() if why == AT_REST]
    in_noise = [name for name, why in left_out.items() if why == IN_NOISE]
    if at_rest:
        phase_text += f"; the rest frame is also the {' and '.join(at_rest)}"
    if in_noise:
        phase_text += (f"; no {' or '.join(in_noise)}: the volume differs from the rest's "
                       "no more than its frame-to-frame noise would make it")
    rows.append(("Phases", phase_text + (f" (volume phases from the {summary['phases_from']})"
                                         if summary.get("phases_from") else
                                         " (no volume to find them from)")))
    if volume is not None:
        rows.append(("Organ volume (mask)",
                     f"{number(volume.min() / 1000, 'mL')} to {number(volume.max() / 1000, 'mL')}"
                     f" ({number(100 * np.ptp(volume) / volume[0], '%')} of frame "
                     f"{int(stage['frames'][0])}'s)"))
    spacing = stage.attrs.get("voxel_size_mm")
    spacing = np.asarray(json.loads(spacing), dtype=np.float64) if spacing else None
    if volume is not None and spacing is not None:
        across = voxels_across(float(volume[0]), spacing)
        small = (f"; under {SMALL_ORGAN_VOXELS:g}, small for its voxels: tracking errs more "
                 "on such organs (docs/accuracy.md), check it with `bladder4d phantom --from`, "
                 "`run --truth` and `score`" if across < SMALL_ORGAN_VOXELS else "")
        rows.append(("Organ size against the voxels",
                     f"a ball of its volume: {across:.1f} voxels of "
                     f"{number(float(spacing.max()), 'mm')} in radius{small}"))
    working = stage.attrs.get("working_voxel_mm")
    if (working is not None and spacing is not None and "radius" in data
            and float(working) > spacing.min() * (1 + 1e-6)):
        bound = stage.config.get("feature", {}).get("max_cells")
        rows.append(("Working grid of the feature",
                     f"{number(float(working), 'mm')} voxels, coarser than the image's: the "
                     f"feature's sphere (R = {number(float(data['radius'][0]), 'mm')}) at most "
                     f"{bound} voxels across (feature.max_cells; docs/choices.md)"))
    if error is not None and len(error) > 1:
        worst = int(np.argmax(error))
        rows.append(("Tracking: mean contour error",
                     f"{number(float(np.mean(error[1:])), 'mm')} over the frames; worst "
                     f"{number(float(error[worst]), 'mm')} at {_when(frames, times, unit, worst)}"))
    back = data.get("track_error_back")
    if back is not None and len(back) > 1 and spacing is not None:
        limit = contour_tolerance(spacing)
        short = leaves_contour(back, spacing)
        rows.append(("Tracking: the contour's distance to the mesh",
                     f"{number(float(np.mean(back[1:])), 'mm')} over the frames against "
                     f"{number(float(back[0]), 'mm')} at {_when(frames, times, unit, 0)}, "
                     "where the mesh was made (its chords, and what it smooths over); "
                     + (f"more than {number(limit, 'mm')} (half a voxel) above that at "
                        f"{len(short)} frame(s): "
                        + listed([_when(frames, times, unit, i) for i in short])
                        + ": there the mesh leaves part of the contour, a motion beyond the "
                        "registration's reach or a failed segmentation" if short else
                        f"no frame more than {number(limit, 'mm')} (half a voxel) above that: "
                        "the mesh reaches the whole contour")))
    border = data.get("track_border_voxels")
    cut = [] if border is None else [i for i in range(len(border)) if border[i] > 0]
    if cut:
        rows.append(("Frames cut by the field of view",
                     f"the organ reaches the image border at {len(cut)} frame(s): "
                     + listed([_when(frames, times, unit, i) for i in cut])
                     + ": there the mesh follows the border, not the organ"))
    if volume is not None and len(volume) > 1:
        jumps = volume_jumps(list(range(len(volume))), list(volume))  # rows
        if jumps:
            rows.append(("Mask volume jumps",
                         f"more than {VOLUME_JUMP:g}x from the frame before, or more than "
                         f"{VOLUME_SPIKE:g}x from both neighbours, at "
                         + listed([_when(frames, times, unit, i) for i in jumps])
                         + ": check their segmentation (the mesh follows the masks)"))
    shift = data.get("track_temporal_shift")
    if shift is not None and len(shift) > 1:
        most = int(np.argmax(shift))
        rows.append(("Tracking: smoothed over time",
                     (f"the vertices moved by {number(float(np.mean(shift[1:])), 'mm')} on "
                      f"average, at most {number(float(shift[most]), 'mm')} at "
                      f"{_when(frames, times, unit, most)}" if shift[most] > 0 else
                      "not at all: the cross-validation on the trajectories asked for none")
                     + " (track.temporal_smoothing; docs/choices.md)"))
    kernel = stage.attrs.get("track_kernel_width_mm")
    if kernel is not None:
        automatic = stage.config.get("track", {}).get("kernel_width") == 0
        rows.append(("Tracking: length scales",
                     f"deformation kernel {number(float(kernel), 'mm')}"
                     + (" (automatic: from the mesh's edges and the slices)" if automatic
                        else "")
                     + ", finest attachment width "
                     f"{number(float(stage.attrs['track_attachment_width_mm']), 'mm')} "
                     "(track.kernel_width, track.attachment_width; docs/choices.md)"))
    if truth_error is not None:
        worst = int(np.argmax(truth_error))
        rows.append(("Vertex error against the known motion",
                     f"{number(float(np.mean(truth_error)), 'mm')} mean; worst frame "
                     f"{number(float(truth_error[worst]), 'mm')} at "
                     f"{_when(frames, times, unit, worst)}"
                     + _split_text(truth_scores) + _strain_text(truth_scores)))
    for check in summary.get("self_check") or []:
        rows.append((f"Self-check on this anatomy: {check['motion']}", _self_check_text(check)))
    quality = json.loads(stage.attrs.get("mesh_quality", "{}") or "{}")
    if quality:
        repair = quality.get("topology_repair") or {}
        cut_off = quality.get("surface_to_mesh_max_mm")
        rows.append(("Mesh quality",
                     f"{quality.get('vertices')} vertices, {quality.get('quads')} quads, "
                     f"{number(quality.get('surface_distance_mean_mm'), 'mm')} mean distance "
                     "to the mask surface"
                     + (f"; the mask surface within {number(cut_off, 'mm')} of the mesh "
                        f"(95 % within {number(quality.get('surface_to_mesh_p95_mm'), 'mm')})"
                        if cut_off is not None else "")
                     + (f"; a wall: its lumen filled ({repair.get('lumen_voxels')} voxels)"
                        if repair.get("lumen_voxels") else "")
                     + (f"; topology repaired: {repair.get('voxels_changed')} voxels changed"
                        if repair.get("voxels_changed") else "")))
    rows.append(("Most stable / most deforming vertex",
                 f"{summary['stable_vertex']} / {summary['deforming_vertex']}"))
    if summary.get("note"):
        rows.append(("Note", summary["note"]))
    per_frame = ["<tr><th>frame</th>" + ("<th>time (s)</th>" if unit == "s" else "")
                 + "<th>r</th><th>volume (mL)</th><th>contour error (mm)</th></tr>"]
    for i, t in enumerate(stage["frames"]):
        per_frame.append(
            f"<tr><td>{int(t)}</td>" + (f"<td>{times[i]:.3g}</td>" if unit == "s" else "")
            + f"<td>{number(float(correlation[i]), digits=4)}</td>"
            f"<td>{number(None if volume is None else float(volume[i]) / 1000)}</td>"
            f"<td>{number(None if error is None else float(error[i]))}</td></tr>")
    links = " · ".join(f'<a href="{name}">{label}</a>' for name, label in (
        ("correlation.csv", "curves (CSV)"), ("correlation.h5", "curves (HDF5)"),
        ("series/series.pvd", "4D mesh series (ParaView)")))
    body = (f"<h1>bladder4d: {html.escape(stage.path.parent.name or stage.path.name)}</h1>"
            f"<table>{_rows(rows)}</table>"
            + "".join(_figure(p, c) for p, c in figures)
            + f"<details><summary>Per-frame values</summary><table>{''.join(per_frame)}"
            "</table></details>"
            f"<p>Files: {links}</p>"
            "<details><summary>Parameters</summary><pre>"
            f"{html.escape(json.dumps(stage.config, indent=1))}</pre></details>")
    with atomic_path(path) as tmp:
        tmp.write_text(_page(f"bladder4d report: {stage.path}", body))
    return path


def write_subjects_report(path: Path, rows: list[dict], figure: Path, feature: str) -> Path:
    """Several subjects: their curves overlaid and one row each, linking to their reports."""
    head = ("<tr><th>subject</th><th>frames</th><th>lowest r</th><th>at frame</th>"
            "<th>mean contour error</th><th>volume change</th></tr>")
    body_rows = "".join(
        f'<tr><td><a href="{html.escape(r["subject"])}/report.html">{html.escape(r["subject"])}'
        f"</a></td><td>{r['frames']}</td><td>{number(r['min_correlation'], digits=4)}</td>"
        f"<td>{number(r['min_correlation_frame'])}</td>"
        f"<td>{number(r['contour_error_mean_mm'], 'mm')}</td>"
        f"<td>{number(r['volume_change_percent'], '%')}</td></tr>" for r in rows)
    body = (f"<h1>bladder4d: {len(rows)} subjects</h1><table>{head}{body_rows}</table>"
            + _figure(figure, f"Pearson correlation of the {feature} feature map of each "
                              "frame with the reference frame's, every subject.")
            + '<p>Files: <a href="subjects.csv">table (CSV)</a></p>')
    with atomic_path(path) as tmp:
        tmp.write_text(_page("bladder4d: subjects", body))
    return path
