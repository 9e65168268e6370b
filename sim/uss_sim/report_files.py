"""Where a report named NAME goes: NAME.md (the table) and NAME.json (the same numbers), for uss-eval and
uss-eval-summary alike. Kept apart from evaluate.py so that the summary tool does not import the simulator."""

from __future__ import annotations

import json
from pathlib import Path


def report_paths(name: str | Path) -> tuple[Path, Path]:
    """NAME.md and NAME.json. NAME may end in .md or .json; any other dot stays part of the name
    (dt_aim_0.33 -> dt_aim_0.33.md, where Path.with_suffix would give dt_aim_0.md)."""
    path = Path(name)
    if path.suffix in (".md", ".json"):
        path = path.with_suffix("")
    return path.with_name(path.name + ".md"), path.with_name(path.name + ".json")


def write_report(name: str | Path, text: str, report: dict | list) -> tuple[Path, Path]:
    """NAME.md holding `text` and NAME.json holding `report`, their folder made if need be; returns the two."""
    md, js = report_paths(name)
    md.parent.mkdir(parents=True, exist_ok=True)
    md.write_text(text)
    js.write_text(json.dumps(report, indent=1))
    return md, js
