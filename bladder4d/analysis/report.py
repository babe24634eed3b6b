"""The one-page HTML report of a correlated subject."""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path

import numpy as np

from bladder4d.io import atomic_path


def write_report(path: Path, source: Path, summary: dict, pngs: list[Path], stage) -> Path:
    def img(p: Path) -> str:
        return (f'<figure><img src="data:image/png;base64,'
                f'{base64.b64encode(p.read_bytes()).decode()}" alt="{p.name}"></figure>')

    rows = "".join(f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(json.dumps(v))}</td></tr>"
                   for k, v in summary.items() if k != "output")
    errors = stage.data.get("diagnostics/seconds")
    page = f"""<!doctype html><html><head><meta charset="utf-8">
<title>bladder4d report: {html.escape(source.name)}</title>
<style>body{{font-family:sans-serif;max-width:960px;margin:2em auto}}
img{{max-width:100%}} th{{text-align:left;padding-right:1em}}</style></head><body>
<h1>bladder4d report</h1><p>Features file: <code>{html.escape(str(source))}</code></p>
<table>{rows}</table>{''.join(img(p) for p in pngs)}
<h2>Parameters</h2><pre>{html.escape(json.dumps(stage.config, indent=1))}</pre>
<p>Feature seconds per frame: {html.escape(str(None if errors is None else
                                                 round(float(np.mean(errors)), 3)))}</p>
</body></html>"""
    with atomic_path(path) as tmp:
        tmp.write_text(page)
    return path
