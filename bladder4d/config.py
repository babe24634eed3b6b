"""Parameters: the packaged defaults (paper values), a user file, then command-line overrides."""

from __future__ import annotations

import copy
import json
import sys
from importlib import resources
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from bladder4d.errors import BadInput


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
            raise BadInput(f"{origin}: unknown config section [{section}]")
        for key, value in values.items():
            if key not in config[section]:
                raise BadInput(f"{origin}: unknown parameter {section}.{key}")
            default = config[section][key]
            if isinstance(default, float) and isinstance(value, int):
                value = float(value)
            if type(value) is not type(default) and not (
                isinstance(default, list) and isinstance(value, (list, tuple))
            ):
                raise BadInput(
                    f"{origin}: {section}.{key} must be {type(default).__name__}, got {value!r}"
                )
            config[section][key] = copy.deepcopy(list(value) if isinstance(value, tuple) else value)


def to_json(config: dict) -> str:
    """Canonical JSON (sorted keys) of a parameter set: stored in every output file."""
    return json.dumps(config, sort_keys=True)
