"""The batch manifest: one row per subject (TSV or CSV with a header)."""

from __future__ import annotations

import csv
import re
from dataclasses import dataclass
from pathlib import Path

from bladder4d.config import load as load_config
from bladder4d.errors import BadInput

REQUIRED = ("subject", "sequence")
OPTIONAL = ("label", "config")
# Subject names become folder names and Snakemake wildcards: keep them plain.
NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
RESERVED = {"compare", "logs"}


@dataclass(frozen=True)
class Subject:
    """One manifest row; paths are absolute (relative ones resolved against the manifest)."""

    name: str
    sequence: Path
    label: int | None = None
    config: Path | None = None

    def stage_options(self) -> list[str]:
        """The ``--label`` / ``--config`` options of this subject's stage commands."""
        options = []
        if self.label is not None:
            options += ["--label", str(self.label)]
        if self.config is not None:
            options += ["--config", str(self.config)]
        return options


def read_manifest(path: str | Path, default_config: str | Path | None = None) -> list[Subject]:
    """Parse and check a manifest; every problem is reported at once in one BadInput.

    Columns: ``subject``, ``sequence`` (required), ``label``, ``config`` (optional). A row
    without a config uses ``default_config``. The delimiter is a tab for .tsv/.txt, a comma
    for .csv, else sniffed.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise BadInput(f"{path}: manifest not found") from None
    except (UnicodeDecodeError, IsADirectoryError):
        raise BadInput(f"{path}: not a text manifest") from None
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise BadInput(f"{path}: empty manifest (needs a header: subject, sequence)")
    suffix = path.suffix.lower()
    delimiter = "\t" if suffix in (".tsv", ".txt", ".tab") else "," if suffix == ".csv" else (
        "\t" if "\t" in lines[0] else ",")
    rows = list(csv.DictReader(lines, delimiter=delimiter))
    header = [h.strip() for h in (csv.DictReader(lines, delimiter=delimiter).fieldnames or [])]
    problems: list[str] = []
    missing = [c for c in REQUIRED if c not in header]
    if missing:
        raise BadInput(f"{path}: missing column(s) {', '.join(missing)} (header: "
                       f"{', '.join(header) or 'none'})")
    unknown = [c for c in header if c not in REQUIRED + OPTIONAL]
    if unknown:
        problems.append(f"unknown column(s) {', '.join(unknown)}")
    base = path.resolve().parent
    subjects, seen = [], set()
    for number, raw in enumerate(rows, start=2):
        row = {(k or "").strip(): (v or "").strip() for k, v in raw.items()}
        where = f"line {number}"
        name = row["subject"]
        if not name:
            problems.append(f"{where}: empty subject")
            continue
        if not NAME.match(name) or name in RESERVED:
            problems.append(f"{where}: subject {name!r} is not a plain folder name "
                            f"(letters, digits, _ . -; not {', '.join(sorted(RESERVED))})")
        if name in seen:
            problems.append(f"{where}: duplicate subject {name!r}")
        seen.add(name)
        sequence = _resolve(row["sequence"], base)
        if not row["sequence"]:
            problems.append(f"{where}: {name}: empty sequence")
        elif not sequence.exists():
            problems.append(f"{where}: {name}: sequence {row['sequence']} not found")
        label = None
        if row.get("label"):
            try:
                label = int(row["label"])
            except ValueError:
                problems.append(f"{where}: {name}: label {row['label']!r} is not an integer")
        config = _resolve(row["config"], base) if row.get("config") else (
            Path(default_config).resolve() if default_config else None)
        if config is not None and not config.is_file():
            problems.append(f"{where}: {name}: config {config} not found")
        elif config is not None:
            try:
                load_config(config)
            except BadInput as exc:
                problems.append(f"{where}: {name}: {exc}")
        subjects.append(Subject(name, sequence, label, config))
    if not rows:
        problems.append("no subjects (only a header)")
    if problems:
        raise BadInput(f"{path}: {len(problems)} problem(s): " + "; ".join(problems))
    return subjects


def _resolve(text: str, base: Path) -> Path:
    path = Path(text).expanduser()
    return path if path.is_absolute() else (base / path)
