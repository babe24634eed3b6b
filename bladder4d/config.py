"""Parameters: the packaged defaults (paper values), a user file, then command-line overrides."""

from __future__ import annotations

import copy
import difflib
import math
import sys
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from bladder4d.errors import BadInput


@dataclass(frozen=True)
class Domain:
    """The values a parameter may take: a closed/open numeric range, or a set of choices.

    The type is the default's (paper.toml); a list parameter of ``length`` elements checks
    each element against the range.
    """

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    choices: tuple = ()
    length: int | None = None

    def problem(self, value: Any) -> str | None:
        """None when ``value`` is allowed, else what is allowed."""
        if self.length is not None:
            if len(value) != self.length:
                return f"{self.length} values"
            bad = [self.problem_one(v) for v in value]
            return next((f"{self.length} values, each {b}" for b in bad if b), None)
        return self.problem_one(value)

    def problem_one(self, value: Any) -> str | None:
        if self.choices:
            return None if value in self.choices else "one of " + ", ".join(
                repr(c) for c in self.choices) + _did_you_mean(str(value), self.choices)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return None
        ok = math.isfinite(value)
        if self.low is not None:
            ok &= value > self.low if self.low_open else value >= self.low
        if self.high is not None:
            ok &= value < self.high if self.high_open else value <= self.high
        return None if ok else self.describe("a whole number" if isinstance(value, int)
                                             else "a finite number")

    def describe(self, kind: str = "a finite number") -> str:
        low = "" if self.low is None else f"{'>' if self.low_open else '>='} {self.low:g}"
        high = "" if self.high is None else f"{'<' if self.high_open else '<='} {self.high:g}"
        return " ".join([kind, " and ".join(p for p in (low, high) if p)]).strip()


def _range(low=None, high=None, *, open_low=False, open_high=False, length=None) -> Domain:
    return Domain(low, high, open_low, open_high, length=length)


def _positive(high=None, length=None) -> Domain:
    return Domain(0, high, low_open=True, length=length)


def _choice(*values) -> Domain:
    return Domain(choices=values)


MAX_VERTICES = 200_000  # a quad mesh finer than this takes Instant Meshes minutes and GBs
ANY = Domain()
# Every parameter's domain; a value outside it is refused before any work starts.
SCHEMA: dict[str, dict[str, Domain]] = {
    "input": {"threshold": ANY},
    "mesh": {
        "vertices": _range(4, MAX_VERTICES), "edge_length": _range(0),
        "smoothing": _range(0, 20), "relax_iterations": _range(0, 1000),
        "extractions": _range(1, 20),
        "topology": _choice("auto", "sphere", "keep"), "min_vertices": _range(4, MAX_VERTICES),
    },
    "track": {
        "kernel_width": _range(0), "time_points": _range(2, 200),
        "method": _choice("euler", "midpoint", "rk4"),
        "attachment": _choice("varifold", "pointcloud", "chamfer"),
        "attachment_width": _positive(), "coarse_to_fine": _range(1, 8),
        "attachment_cell": _positive(), "attachment_max_cells": _range(10),
        "affine_start": ANY, "affine_regularity": _range(0), "affine_robust": ANY,
        "unseen_rotation": _range(0, 1), "regularity": _range(0),
        "controls": _choice("vertices", "grid"), "max_controls": _range(4),
        "control_spacing": _positive(),
        "mode": _choice("anchored", "sequential"), "contour_step": _range(1, 16),
        "contour_smoothing": _range(0, 10), "resample_ratio": _range(0, 100),
        "grid_weighting": _range(0), "max_iterations": _range(1, 100_000),
        "tolerance": _range(0, 1, open_high=True),
        "dtype": _choice("float32", "float64"), "checkpoint_every": _range(1),
        "segment_frames": _range(0), "temporal_smoothing": _choice("auto", "off"),
    },
    "feature": {
        "erosion": _choice("euclidean", "cross"), "erosion_depth": _positive(),
        "erosion_iterations": _range(0, 100),
        "erosion_fraction": _range(0, 0.5, open_high=True), "surface_smoothing": _range(0, 10),
        "radius_factor": _positive(),
        "outer_value": _positive(), "laplace_solver": _choice("multigrid", "cg", "jacobi"),
        "laplace_tolerance": _positive(1), "length_solver": _choice("ordered", "relaxation"),
        "length_tolerance": _positive(), "max_iterations": _range(1),
        "margin": _range(1, 64), "resample_ratio": _range(0, 100),
        "max_cells": _range(0), "dtype": _choice("float32", "float64"),
        "knn": _range(3, 1000), "checkpoint_seconds": _range(0),
    },
    "correlate": {"reference": _range(0), "ring": _range(0, 20)},
    "phantom": {
        "frames": _range(1, 100_000), "period": _range(2), "shape": _range(16, 1024, length=3),
        "voxel_size": _positive(length=3), "frame_interval": _positive(),
        "semi_axes": _positive(length=3), "dome": _positive(), "skew": _range(-2, 2),
        "scaling": _range(-0.9, 0.9, length=3), "push": _range(0), "push_width": _positive(),
        "noise": _range(0, 1), "jitter": _range(0), "jitter_length": _positive(),
        "seed": _range(0), "grid_offset": _range(0, 1, open_high=True),
    },
    "batch": {
        **{f"threads_{s}": _range(1, 1024) for s in ("mesh", "track", "feature", "correlate")},
        **{f"mem_mb_{s}": _range(100) for s in ("mesh", "track", "feature", "correlate")},
        "runtime_track": _range(1),
    },
}


def _did_you_mean(word: str, options) -> str:
    close = difflib.get_close_matches(word, list(options), n=1, cutoff=0.6)
    return f"; did you mean {close[0]!r}?" if close else ""


def feature_options(config: dict) -> dict[str, Any]:
    """The keyword arguments of :func:`bladder4d.features.geodesic_field` from ``[feature]``
    (the one place where TOML keys meet the function's parameter names)."""
    f = config["feature"]
    return {"erosion": f["erosion"], "erosion_depth_mm": f["erosion_depth"],
            "erosion_iterations": f["erosion_iterations"],
            "erosion_fraction": f["erosion_fraction"],
            "surface_smoothing": f["surface_smoothing"], "radius_factor": f["radius_factor"],
            "outer_value": f["outer_value"], "laplace_solver": f["laplace_solver"],
            "laplace_tolerance": f["laplace_tolerance"], "length_solver": f["length_solver"],
            "length_tolerance_mm": f["length_tolerance"],
            "max_iterations": f["max_iterations"], "margin_voxels": f["margin"],
            "resample_ratio": f["resample_ratio"], "max_cells": f["max_cells"],
            "dtype": f["dtype"]}


def track_options(config: dict) -> dict[str, Any]:
    """The keyword arguments of :func:`bladder4d.tracking.track_sequence` from ``[track]``
    and the ``[mesh]`` values the frames are cleaned with."""
    t, m = config["track"], config["mesh"]
    return {"kernel_width_mm": t["kernel_width"], "time_points": t["time_points"],
            "method": t["method"], "attachment": t["attachment"],
            "attachment_width_mm": t["attachment_width"], "coarse_to_fine": t["coarse_to_fine"],
            "attachment_cell_mm": t["attachment_cell"],
            "attachment_max_cells": t["attachment_max_cells"],
            "affine_start": t["affine_start"], "affine_regularity": t["affine_regularity"],
            "affine_robust": t["affine_robust"], "unseen_rotation": t["unseen_rotation"],
            "regularity": t["regularity"], "controls": t["controls"],
            "max_controls": t["max_controls"],
            "control_spacing_mm": t["control_spacing"], "mode": t["mode"],
            "contour_step_voxels": t["contour_step"],
            "contour_smoothing_voxels": t["contour_smoothing"],
            "resample_ratio": t["resample_ratio"], "grid_weighting": t["grid_weighting"],
            "max_iterations": t["max_iterations"], "segment_frames": t["segment_frames"],
            "tolerance": t["tolerance"], "dtype": t["dtype"],
            "temporal_smoothing": t["temporal_smoothing"], "smoothing_mm": m["smoothing"],
            "topology": m["topology"], "edge_length_mm": m["edge_length"]}


def defaults() -> dict[str, dict[str, Any]]:
    """The packaged parameter set (``bladder4d/paper.toml``, also ``configs/paper.toml``)."""
    text = resources.files("bladder4d").joinpath("paper.toml").read_text()
    return tomllib.loads(text)


def load(path: str | Path | None = None, overrides: dict[str, dict[str, Any]] | None = None):
    """Defaults, updated by the TOML file at ``path``, then by ``overrides``.

    Unknown sections or keys are refused (a typo must not be silently ignored).
    ``None`` values in ``overrides`` mean "not given on the command line" and are skipped.
    """
    config = defaults()
    if path is not None and not Path(path).is_file():
        raise BadInput(f"{path}: config file not found" if not Path(path).exists() else
                       f"{path}: the config is not a file")
    if path is not None:
        try:
            user = tomllib.loads(Path(path).read_text())
        except FileNotFoundError:
            raise BadInput(f"{path}: config file not found") from None
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise BadInput(f"{path}: not a valid TOML config ({exc})") from None
        _merge(config, user, str(path))
    if overrides:
        cleaned = {s: {k: v for k, v in kv.items() if v is not None} for s, kv in overrides.items()}
        _merge(config, cleaned, "command line")
    return config


def _merge(config: dict, update: dict, origin: str) -> None:
    for section, values in update.items():
        if section not in config or not isinstance(values, dict):
            raise BadInput(f"{origin}: unknown config section [{section}]"
                           + _did_you_mean(section, config))
        for key, value in values.items():
            if key not in config[section]:
                raise BadInput(f"{origin}: unknown parameter {section}.{key}"
                               + _did_you_mean(key, config[section]))
            default = config[section][key]
            if isinstance(default, float) and isinstance(value, int):
                value = float(value)
            if type(value) is not type(default) and not (
                isinstance(default, list) and isinstance(value, (list, tuple))
            ):
                raise BadInput(
                    f"{origin}: {section}.{key} must be {type(default).__name__}, got {value!r}"
                )
            problem = SCHEMA[section][key].problem(value)
            if problem:
                raise BadInput(f"{origin}: {section}.{key} = {value!r} is not allowed; "
                               f"it must be {problem}")
            config[section][key] = copy.deepcopy(list(value) if isinstance(value, tuple) else value)
