"""``bladder4d batch``: hand the packaged Snakefile to Snakemake, then summarise."""

from __future__ import annotations

import importlib.util
import json
import logging
import subprocess
import sys
from importlib import resources
from pathlib import Path

from bladder4d.errors import BadInput, RunFailed
from bladder4d.workflow.manifest import read_manifest
from bladder4d.workflow.summary import format_table, summarise, write_summary

log = logging.getLogger("bladder4d")


def snakefile() -> Path:
    """Path of the Snakefile shipped inside the package."""
    return Path(str(resources.files("bladder4d.workflow").joinpath("Snakefile")))


def snakemake_command(manifest: Path, outdir: Path, config_path: Path | None,
                      cores: int | None, jobs: int | None, profile: Path | None,
                      executor: str | None, dry_run: bool, quiet: bool) -> list[str]:
    """The ``python -m snakemake ...`` command line of a batch (no shell involved)."""
    overrides = [f"manifest={json.dumps(str(manifest.resolve()))}"]
    if config_path is not None:
        overrides.append(f"config={json.dumps(str(Path(config_path).resolve()))}")
    command = [sys.executable, "-m", "snakemake", "--snakefile", str(snakefile()),
               "--directory", str(outdir), "--config", *overrides,
               "--keep-going", "--rerun-incomplete", "--printshellcmds"]
    command += ["--cores", str(cores) if cores else "all"]
    if jobs:
        command += ["--jobs", str(jobs)]
    if profile is not None:
        command += ["--profile", str(profile)]
    if executor:
        command += ["--executor", executor]
    if dry_run:
        command += ["--dry-run"]
    if quiet:
        command += ["--quiet", "all"]
    return command


def run_batch(manifest: Path, outdir: Path, config_path: Path | None = None,
              cores: int | None = None, jobs: int | None = None, profile: Path | None = None,
              executor: str | None = None, dry_run: bool = False, quiet: bool = False) -> dict:
    """Run every subject of ``manifest`` into ``outdir/SUBJECT`` (one failure does not stop
    the others), write ``outdir/summary.csv`` and return the summary.

    Raises BadInput for a malformed manifest (before anything runs) and RunFailed, after the
    summary is written, when a subject failed.
    """
    if importlib.util.find_spec("snakemake") is None:
        raise BadInput("batch needs Snakemake: pip install 'bladder4d[batch]'")
    if executor and executor != "local" and importlib.util.find_spec(
            f"snakemake_executor_plugin_{executor.replace('-', '_')}") is None:
        raise BadInput(f"--executor {executor} needs its plugin: pip install "
                       f"snakemake-executor-plugin-{executor}")
    if profile is not None and not Path(profile).is_dir():
        raise BadInput(f"--profile {profile}: not a folder")
    subjects = read_manifest(manifest, config_path)  # every problem up front
    outdir.mkdir(parents=True, exist_ok=True)
    command = snakemake_command(manifest, outdir, config_path, cores, jobs, profile, executor,
                                dry_run, quiet)
    log.info("running: %s", " ".join(command))
    # Snakemake's own report goes to our stderr (stdout stays free for --json).
    result = subprocess.run(command, stdout=sys.stderr, stderr=sys.stderr)
    if dry_run:
        if result.returncode != 0:
            raise RunFailed(f"snakemake --dry-run failed (exit {result.returncode})")
        return {"output": str(outdir), "subjects": len(subjects), "dry_run": True}
    rows = summarise(subjects, outdir)
    summary_csv = write_summary(rows, outdir / "summary.csv")
    if not quiet:
        print(format_table(rows), file=sys.stderr)
    failed = [r for r in rows if r["status"] != "done"]
    if failed:
        details = "; ".join(f"{r['subject']}: {r['status']}"
                            + (f" ({r['error']}; log {r['log']})" if r["error"] else "")
                            for r in failed)
        raise RunFailed(f"{len(failed)} of {len(rows)} subject(s) did not finish: {details}; "
                        f"summary {summary_csv}")
    if result.returncode != 0:
        raise RunFailed(f"snakemake exited with {result.returncode}; see "
                        f"{outdir / '.snakemake' / 'log'}")
    return {"output": str(outdir), "subjects": len(rows), "summary": str(summary_csv),
            "compare": str(outdir / "compare" / "subjects.csv") if len(rows) > 1 else None}
