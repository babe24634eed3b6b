"""Stage drivers: files in -> pure functions -> files out. The CLI, ``run`` and the batch
workflow call these; each module is one stage."""

from bladder4d.pipeline.common import check_outputs
from bladder4d.pipeline.correlate import correlate_stage
from bladder4d.pipeline.feature import feature_stage
from bladder4d.pipeline.mesh import mesh_from, mesh_stage, read_mesh
from bladder4d.pipeline.phantom import make_phantom
from bladder4d.pipeline.run import run_all
from bladder4d.pipeline.score import score_stage
from bladder4d.pipeline.track import track_stage

__all__ = ["check_outputs", "correlate_stage", "feature_stage", "make_phantom", "mesh_from",
           "mesh_stage", "read_mesh", "run_all", "score_stage", "track_stage"]
