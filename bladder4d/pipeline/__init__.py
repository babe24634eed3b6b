"""Stage drivers: files in -> pure functions -> files out. The CLI, ``run`` and the batch
workflow call these; each module is one stage. Imported on first use, so that the command
line starts without loading torch."""

import importlib

_WHERE = {
    "check_outputs": "common", "correlate_stage": "correlate", "feature_stage": "feature",
    "mesh_from": "mesh", "mesh_stage": "mesh", "read_mesh": "mesh",
    "make_phantom": "phantom", "run_all": "run", "score_stage": "score",
    "track_stage": "track",
}
__all__ = sorted(_WHERE)


def __getattr__(name: str):
    if name in _WHERE:
        return getattr(importlib.import_module(f"bladder4d.pipeline.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'bladder4d.pipeline' has no attribute {name!r}")
