"""Temporal correlation of feature maps and regional feature evolution (pure numpy)."""

from __future__ import annotations

import numpy as np


def pearson_over_time(maps: np.ndarray, reference: int = 0) -> np.ndarray:
    """(T,) Pearson r between each frame's map (T, N) and the reference frame's map.

    A constant map (zero variance) has no defined correlation: NaN, not an error.
    """
    maps = np.asarray(maps, dtype=np.float64)
    centred = maps - maps.mean(1, keepdims=True)
    ref = centred[reference]
    num = centred @ ref
    den = np.sqrt((centred**2).sum(1) * (ref**2).sum())
    with np.errstate(divide="ignore", invalid="ignore"):
        r = num / den
    r[den <= 1e-300] = np.nan
    return np.clip(r, -1.0, 1.0)


def regional_curve(maps: np.ndarray, region: np.ndarray) -> np.ndarray:
    """(T,) mean feature over the vertex ids ``region``, normalised by its frame-0 value
    (the paper plots f(t) / f(0) so that regions are comparable)."""
    curve = np.asarray(maps)[:, region].mean(1)
    return curve / curve[0] if curve[0] != 0 else curve


def stable_and_deforming(maps: np.ndarray) -> tuple[int, int]:
    """Vertex ids of the smallest and largest temporal variance of the feature."""
    var = np.nanvar(np.asarray(maps), axis=0)
    return int(np.nanargmin(var)), int(np.nanargmax(var))


def phases(correlation: np.ndarray, volume: np.ndarray | None = None) -> dict[str, int]:
    """Frames of maximum inspiration/expiration: extremes of the organ volume when known
    (smallest volume = strongest compression = inspiration), else the correlation minimum."""
    if volume is not None and np.ptp(volume) > 0:
        return {"inspiration": int(np.argmin(volume)), "expiration": int(np.argmax(volume))}
    finite = np.where(np.isfinite(correlation), correlation, np.inf)
    return {"inspiration": int(np.argmin(finite)), "expiration": 0}
