"""PNG pictures with matplotlib (Agg backend: no screen needed)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

from bladder4d.io.atomic import atomic_path  # noqa: E402

SIZE = (8.0, 5.0)
DPI = 100


def _save(fig, path: Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=DPI)
    plt.close(fig)
    return path


def correlation_plot(path: Path, time: np.ndarray, curves: dict[str, np.ndarray],
                     time_label: str) -> Path:
    fig, ax = plt.subplots(figsize=SIZE)
    for name, curve in curves.items():
        ax.plot(time, curve, label=name, lw=2 if name == "geodesic" else 1)
    ax.set_xlabel(time_label)
    ax.set_ylabel("Pearson r with the reference frame")
    ax.set_title("Temporal correlation of the feature maps")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def regional_plot(path: Path, time: np.ndarray, curves: dict[str, np.ndarray], feature: str,
                  time_label: str) -> Path:
    fig, ax = plt.subplots(figsize=SIZE)
    for name, curve in curves.items():
        ax.plot(time, curve, label=name)
    ax.set_xlabel(time_label)
    ax.set_ylabel(f"{feature} / its value at the reference frame")
    ax.set_title(f"Regional evolution of the {feature} feature (vertex and its one-ring)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def mesh_maps(path: Path, vertices: np.ndarray, faces: np.ndarray, frames: dict[str, int],
              values: np.ndarray, feature: str) -> Path:
    """The quad mesh coloured by the feature at each named frame and its difference to rest
    (blue - to red +, like the paper's Fig. 8)."""
    names = list(frames)
    fig = plt.figure(figsize=(4 * len(names), 7))
    vmin, vmax = np.nanmin(values), np.nanmax(values)
    rest = values[frames[names[0]]]
    diff_lim = max(np.nanmax(np.abs(values[list(frames.values())] - rest)), 1e-12)
    for col, name in enumerate(names):
        t = frames[name]
        for row, (vals, cmap, lims, label) in enumerate((
            (values[t], "viridis", (vmin, vmax), feature),
            (values[t] - rest, "coolwarm", (-diff_lim, diff_lim), f"{feature} - rest"),
        )):
            ax = fig.add_subplot(2, len(names), row * len(names) + col + 1, projection="3d")
            face_vals = vals[faces].mean(1)
            norm = matplotlib.colors.Normalize(*lims)
            colours = matplotlib.colormaps[cmap](norm(face_vals))
            poly = Poly3DCollection(vertices[t][faces], facecolors=colours, edgecolors="k",
                                    linewidths=0.1)
            ax.add_collection3d(poly)
            lo, hi = vertices[t].min(0), vertices[t].max(0)
            ax.set_xlim(lo[0], hi[0])
            ax.set_ylim(lo[1], hi[1])
            ax.set_zlim(lo[2], hi[2])
            ax.set_box_aspect(hi - lo)
            ax.set_axis_off()
            ax.set_title(f"{name} (frame {t})" if row == 0 else f"{name}: difference to rest",
                         fontsize=9)
            fig.colorbar(matplotlib.cm.ScalarMappable(norm, cmap), ax=ax, shrink=0.6,
                         label=label)
    fig.tight_layout()
    return _save(fig, path)


def heatmap(path: Path, matrix: np.ndarray, labels: list[str], title: str) -> Path:
    fig, ax = plt.subplots(figsize=(6, 5))
    im = ax.imshow(matrix, cmap="magma")
    ax.set_xticks(range(len(labels)), labels, rotation=45, ha="right")
    ax.set_yticks(range(len(labels)), labels)
    ax.set_title(title)
    fig.colorbar(im, ax=ax)
    fig.tight_layout()
    return _save(fig, path)
