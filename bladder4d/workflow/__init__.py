"""Batches of subjects: the manifest, the packaged Snakefile, and the summary table.

The per-subject pipeline (mesh -> track -> feature -> correlate) and the comparison across
subjects are Snakemake rules (``workflow/Snakefile``) that call the ``bladder4d`` stage
commands on the stage files, so reruns, ``--keep-going`` and clusters are Snakemake's job.
"""

from bladder4d.workflow.manifest import Subject, read_manifest
from bladder4d.workflow.summary import summarise, write_summary

__all__ = ["Subject", "read_manifest", "summarise", "write_summary"]
