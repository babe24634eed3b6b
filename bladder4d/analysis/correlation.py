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
    # the same products and sums in the numerator as in the norms, so that the reference
    # frame's r is exactly 1 (a BLAS dot product rounds differently)
    num = (centred * ref).sum(1)
    squares = (centred * centred).sum(1)
    den = np.sqrt(squares * squares[reference])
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


# why :func:`breathing_phases` leaves a phase out
AT_REST, IN_NOISE = "at the rest frame", "within the volume's noise"


def volume_noise(volume: np.ndarray) -> float:
    """The frame-to-frame noise of a volume curve (T,), in its units: a robust standard
    deviation from its second differences (1.4826 median |d2 V| / sqrt 6, which is sigma for
    white noise), which a motion sampled smoothly in time barely has, while where the slices
    fall on a moving organ changes its voxel count from frame to frame. 0 below 5 frames (too
    few differences to tell); an overestimate where a few frames sample a fast motion."""
    volume = np.asarray(volume, dtype=np.float64)
    if len(volume) < 5:
        return 0.0
    return float(1.4826 * np.median(np.abs(np.diff(volume, 2))) / np.sqrt(6.0))


def breathing_phases(volume: np.ndarray, reference: int = 0
                     ) -> tuple[dict[str, int], dict[str, str]]:
    """Frames of maximum inspiration and maximum expiration from the organ's volume (T,):
    the smallest volume (the organ most compressed) and the largest, where it differs from
    the ``reference`` frame's by more than noise alone would make it: sigma (2 + sqrt(2 ln
    T)) for the volume's frame-to-frame noise sigma (:func:`volume_noise`), the reference's
    own noise plus the most that T frames of noise reach. Returns (phases, {name: why} for
    those left out: :data:`AT_REST` when the extreme is the reference itself, whose
    difference to itself shows nothing, or :data:`IN_NOISE`: an organ of nearly
    constant volume, such as a bladder pressed into another shape, or one that only
    moves)."""
    volume = np.asarray(volume, dtype=np.float64)
    if len(volume) < 2:
        return {}, {}
    found = {"max inspiration": int(np.argmin(volume)), "max expiration": int(np.argmax(volume))}
    reach = 2.0 + np.sqrt(2.0 * np.log(len(volume)))
    floor = max(reach * volume_noise(volume), 1e-9 * max(abs(volume).max(), 1.0))
    left_out = {name: AT_REST if t == reference else IN_NOISE
                for name, t in found.items()
                if t == reference or abs(volume[t] - volume[reference]) <= floor}
    return {name: t for name, t in found.items() if name not in left_out}, left_out


def least_correlated(correlation: np.ndarray, reference: int = 0) -> int | None:
    """The frame whose map correlates least with the reference's (the curve (T,) of
    :func:`pearson_over_time`): where the feature's pattern has changed most. None when no
    other frame has a defined r below 1."""
    r = np.asarray(correlation, dtype=np.float64).copy()
    r[reference] = np.nan
    if not (np.isfinite(r) & (r < 1.0)).any():
        return None
    return int(np.nanargmin(r))


def spread_over_vertices(maps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T,) mean and (T,) standard deviation over the vertices of a (T, N) map."""
    maps = np.asarray(maps, dtype=np.float64)
    return np.nanmean(maps, axis=1), np.nanstd(maps, axis=1)


def distinct_curves(curves: dict[str, np.ndarray], first: str | None = None
                    ) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """The curves without the undefined ones (all NaN) and without repeats (a curve equal to
    an earlier one, e.g. anisotropy = 1 - sphericity has the same Pearson r), ``first``
    (the feature of interest) kept before any other: (kept, left out with the reason).
    Curves of fewer than 3 frames are not compared (they agree by chance)."""
    kept: dict[str, np.ndarray] = {}
    dropped: dict[str, str] = {}
    order = sorted(curves, key=lambda name: name != first)
    for name in order:
        curve = curves[name]
        if len(curve) < 3:
            kept[name] = curve
            continue
        if not np.isfinite(curve).any():
            dropped[name] = "undefined: its reference map is constant"
            continue
        same = next((k for k, c in kept.items() if np.allclose(c, curve, equal_nan=True,
                                                              rtol=0, atol=1e-9)), None)
        if same is not None:
            dropped[name] = f"the same curve as {same}"
            continue
        kept[name] = curve
    return kept, dropped
