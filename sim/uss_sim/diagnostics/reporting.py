"""What the table-making diagnostics share: their subcommand with its --out option, and the run that measures,
prints and writes."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

from ..report_files import write_report


def add_report_parser(
    subparsers: argparse._SubParsersAction, name: str, summary: str, doc: str | None
) -> argparse.ArgumentParser:
    """The diagnostic's subcommand with its --out option: `summary` in the list of diagnostics, `doc` (its
    module docstring) as its --help description, line breaks kept."""
    parser = subparsers.add_parser(
        name, help=summary, description=doc, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, default=None, help="write OUT.md and OUT.json (default: print only)")
    return parser


def measure_and_report(
    name: str, measure: Callable[[], dict], markdown: Callable[[dict], str], out: Path | None
) -> int:
    """Run `measure`, print its table, and write OUT.md / OUT.json when `out` is given. A missing or malformed
    input is one error line naming the diagnostic, and exit status 2."""
    try:
        report = measure()
    except (FileNotFoundError, ValueError) as exc:
        print(f"uss-sim-diagnose {name}: error: {exc}", file=sys.stderr)
        return 2
    text = markdown(report)
    print(text)
    if out is not None:
        write_report(out, text, report)
    return 0
