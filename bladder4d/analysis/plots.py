"""PNG pictures with matplotlib (Agg backend: no screen needed). World axes are the NIfTI's
RAS+ millimetres: x towards the patient's right, y anterior, z superior."""

from __future__ import annotations

from itertools import cycle
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

from bladder4d.io.atomic import atomic_path  # noqa: E402

DPI = 100
# one style per series: ten colours, then the same colours dashed
STYLES = [(c, ls) for ls in ("-", "--", ":") for c in plt.get_cmap("tab10").colors]


def _save(fig, path: Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    return path


def _legend_outside(ax) -> None:
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)


def correlation_plot(path: Path, time: np.ndarray, curves: dict[str, np.ndarray],
                     time_label: str, feature: str,
                     deformation: dict[str, tuple[np.ndarray, np.ndarray]]) -> Path:
    """Three panels: the ``feature``'s Pearson r on its own scale (it stays near 1); the
    same against the other features' r; and the strain-type features as their change from
    rest, mean and spread over the vertices (a correlation with their constant frame-0 map
    is undefined)."""
    fig, axes = plt.subplots(3, 1, figsize=(9.5, 10), sharex=True)
    ours = curves[feature]
    ax = axes[0]
    ax.plot(time, ours, color="k", lw=2, marker="o", ms=3, label=feature)
    low = float(np.nanmin(ours))
    ax.set_ylim(low - 0.1 * max(1.0 - low, 1e-4), 1.0 + 0.05 * max(1.0 - low, 1e-4))
    ax.set_ylabel("Pearson r")
    ax.set_title(f"{feature} feature: correlation of each frame's map with the reference "
                 "(own scale)", fontsize=10)
    ax.grid(alpha=0.3)
    _legend_outside(ax)
    ax = axes[1]
    styles = cycle(STYLES)
    for name, curve in curves.items():
        if name == feature:
            ax.plot(time, curve, color="k", lw=2.5, label=name)
        else:
            colour, line = next(styles)
            ax.plot(time, curve, color=colour, ls=line, lw=1.3, label=name)
    ax.set_ylabel("Pearson r")
    ax.set_title("against the other features (covariance baselines, thickness)", fontsize=10)
    ax.grid(alpha=0.3)
    _legend_outside(ax)
    ax = axes[2]
    styles = cycle(STYLES)
    for name, (mean, spread) in deformation.items():
        colour, line = next(styles)
        ax.plot(time, mean, color=colour, ls=line, lw=1.5, label=f"{name} (mean)")
        ax.fill_between(time, mean - spread, mean + spread, color=colour, alpha=0.15)
    ax.axhline(0.0, color="0.5", lw=0.8)
    ax.set_ylabel("change from rest (0.1 = 10 %)")
    ax.set_title("strain-type features: mean +- s.d. over the vertices", fontsize=10)
    ax.set_xlabel(time_label)
    ax.grid(alpha=0.3)
    if deformation:
        _legend_outside(ax)
    fig.tight_layout()
    return _save(fig, path)


def regional_plot(path: Path, time: np.ndarray, curves: dict[str, np.ndarray], feature: str,
                  time_label: str) -> Path:
    fig, ax = plt.subplots(figsize=(9.5, 5.5))
    for (name, curve), (colour, line) in zip(curves.items(), cycle(STYLES)):
        ax.plot(time, curve, color=colour, ls=line, label=name)
    ax.set_xlabel(time_label)
    ax.set_ylabel(f"{feature} / its reference value")
    ax.set_title(f"Regional evolution of the {feature} feature (vertex and its ring)",
                 fontsize=10)
    ax.grid(alpha=0.3)
    _legend_outside(ax)
    fig.tight_layout()
    return _save(fig, path)


VIEWS = {"front": 90.0, "back": -90.0}  # seen from anterior (+A) and from posterior


def _draw(ax, vertices, faces, values, cmap, norm, lo, hi, bottom: bool) -> None:
    colours = matplotlib.colormaps[cmap](norm(values[faces].mean(1)))
    ax.add_collection3d(Poly3DCollection(vertices[faces], facecolors=colours,
                                         edgecolors="k", linewidths=0.05))
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(hi - lo, zoom=1.6)
    # seen along A: the R and S axes in mm give the orientation and the scale
    if bottom:
        ax.set_xlabel("R (mm)", fontsize=7, labelpad=-4)
    ax.set_zlabel("S (mm)", fontsize=7, labelpad=-4)
    ax.set_yticks([])
    ax.tick_params(labelsize=6, pad=-1)


# the panel size of the maps, inches: the width, and the range of heights per unit of width
# (the organ's S extent over its R extent, so that a tall or flat organ fills its panels)
PANEL_INCHES = 3.0
PANEL_ASPECT = (0.5, 1.8)


def mesh_maps(path: Path, vertices: np.ndarray, faces: np.ndarray, frames: dict[str, int],
              values: np.ndarray, feature: str, frame_numbers: np.ndarray | None = None
              ) -> Path:
    """The mesh coloured by the feature at each named frame (the first is the rest; one row
    each), seen from the front and from the back, and for the others the difference to the
    rest (blue - to red +, like the paper's Fig. 8). World mm on the axes (RAS+). ``frames``
    are rows of ``vertices`` (T, N, 3) and ``values`` (T, N); ``frame_numbers`` (T,), the
    rows' frames in the sequence, label them (default: the rows)."""
    names = list(frames)
    rest = values[frames[names[0]]]
    shown = np.concatenate([vertices[t] for t in frames.values()])
    lo, hi = shown.min(0), shown.max(0)
    chosen = values[list(frames.values())]
    feature_norm = matplotlib.colors.Normalize(np.nanmin(chosen), np.nanmax(chosen))
    diff = max(float(np.nanmax(np.abs(chosen - rest))), 1e-12)
    diff_norm = matplotlib.colors.Normalize(-diff, diff)
    columns = 4 if len(names) > 1 else 2
    extent = np.maximum(hi - lo, 1e-9)
    panel = PANEL_INCHES * np.clip(extent[2] / extent[0], *PANEL_ASPECT)
    margin_left, head, foot = 0.45, 0.45, 1.3  # inches: row names, column names, colour bars
    width = PANEL_INCHES * columns + margin_left
    height = panel * len(names) + head + foot
    fig = plt.figure(figsize=(width, height))
    grid = fig.add_gridspec(len(names), columns, left=margin_left / width, right=0.99,
                            top=1 - head / height, bottom=foot / height, wspace=0.02,
                            hspace=0.08)
    heads = [f"{feature}, {view}" for view in VIEWS]
    if len(names) > 1:
        heads += [f"difference to rest, {view}" for view in VIEWS]
    for c, text in enumerate(heads):
        box = grid[0, c].get_position(fig)
        fig.text((box.x0 + box.x1) / 2, 1 - 0.35 * head / height, text, ha="center",
                 va="center", fontsize=9)
    for row, name in enumerate(names):
        t = frames[name]
        box = grid[row, 0].get_position(fig)
        number = t if frame_numbers is None else int(frame_numbers[t])
        fig.text(0.3 * margin_left / width, (box.y0 + box.y1) / 2, f"{name}, frame {number}",
                 rotation=90, ha="center", va="center", fontsize=9)
        panels = [(values[t], "viridis", feature_norm)]
        if row:
            panels.append((values[t] - rest, "coolwarm", diff_norm))
        for p, (vals, cmap, norm) in enumerate(panels):
            for v, azimuth in enumerate(VIEWS.values()):
                ax = fig.add_subplot(grid[row, 2 * p + v], projection="3d")
                _draw(ax, vertices[t], faces, vals, cmap, norm, lo, hi,
                      bottom=row == len(names) - 1)
                ax.view_init(elev=8, azim=azimuth)
    bars = [(feature_norm, "viridis", feature)]
    if len(names) > 1:
        bars.append((diff_norm, "coolwarm", f"{feature} - rest"))
    for k, (norm, cmap, label) in enumerate(bars):
        left = margin_left / width + k * 0.5 * (1 - margin_left / width)
        cax = fig.add_axes([left + 0.04, 0.3 * foot / height, 0.4 * (1 - margin_left / width),
                            0.1 * foot / height])
        fig.colorbar(matplotlib.cm.ScalarMappable(norm, cmap), cax=cax,
                     orientation="horizontal", label=label)
    return _save(fig, path)


def quality_plot(path: Path, time: np.ndarray, time_label: str, volumes: dict[str, np.ndarray],
                 phases: dict[str, int], contour_error: np.ndarray | None,
                 tolerance_mm: float | None, truth_error: np.ndarray | None = None,
                 frame_numbers: np.ndarray | None = None) -> Path:
    """The organ's volume over time with the phases marked, and the tracking's per-frame
    contour error against its tolerance (half a voxel), with the vertex error against a
    known motion when there is one. ``phases`` are rows of ``time`` (T,); ``frame_numbers``
    (T,), the rows' frames in the sequence, label them (default: the rows)."""
    rows = 2 if contour_error is not None or truth_error is not None else 1
    fig, axes = plt.subplots(rows, 1, figsize=(9.5, 3.4 * rows), sharex=True, squeeze=False)
    ax = axes[0, 0]
    for (name, volume), (colour, line) in zip(volumes.items(), cycle(STYLES)):
        ax.plot(time, volume / 1000.0, color=colour, ls=line, label=name)
    for (name, t), (colour, _) in zip(phases.items(), cycle(STYLES[3:])):
        number = t if frame_numbers is None else int(frame_numbers[t])
        ax.axvline(time[t], color=colour, ls="--", lw=1, label=f"{name} (frame {number})")
    ax.set_ylabel("volume (mL)")
    ax.set_title("organ volume; phases from the mask volume, and the feature's lowest "
                 "correlation", fontsize=10)
    ax.grid(alpha=0.3)
    _legend_outside(ax)
    if rows == 2:
        ax = axes[1, 0]
        if contour_error is not None:
            ax.plot(time, contour_error, color="k", marker="o", ms=3,
                    label="mean contour error")
        if truth_error is not None:
            ax.plot(time, truth_error, color="tab:blue", marker="s", ms=3,
                    label="mean vertex error against the truth")
        if tolerance_mm is not None:
            ax.axhline(tolerance_mm, color="tab:red", ls="--", lw=1,
                       label=f"half a voxel ({tolerance_mm:.2f} mm)")
        ax.set_ylabel("mm")
        ax.set_title("tracking: mean distance of the vertices to each frame's contour",
                     fontsize=10)
        ax.grid(alpha=0.3)
        _legend_outside(ax)
    axes[-1, 0].set_xlabel(time_label)
    fig.tight_layout()
    return _save(fig, path)


def subjects_plot(path: Path, curves: dict[str, tuple[np.ndarray, np.ndarray]],
                  time_label: str, feature: str) -> Path:
    """Every subject's correlation curve of ``feature`` on one axis: {name: (time, r)}."""
    fig, ax = plt.subplots(figsize=(9.5, 5.5))
    for (name, (time, r)), (colour, line) in zip(curves.items(), cycle(STYLES)):
        ax.plot(time, r, color=colour, ls=line, lw=1.5, label=name)
    ax.set_xlabel(time_label)
    ax.set_ylabel("Pearson r with the reference frame")
    ax.set_title(f"{feature} feature: every subject", fontsize=10)
    ax.grid(alpha=0.3)
    _legend_outside(ax)
    fig.tight_layout()
    return _save(fig, path)
