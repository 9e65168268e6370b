"""`uss-sim-diagnose`: the diagnostics, one subcommand each.

uss-sim-diagnose degraded-teacher --sees front --aim-scale 0.33 --split dt --episodes 20
"""

from __future__ import annotations

import argparse
import sys

from . import degraded_teacher

# Each adds its subcommand with add_parser(subparsers), whose `run` default takes the parsed arguments.
DIAGNOSTICS = (degraded_teacher,)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="uss-sim-diagnose",
        description="Runs that explain a model's uss-eval figures rather than produce them: each changes a policy "
        "on purpose and scores it the way uss-eval does. None of them is a baseline.",
    )
    subparsers = p.add_subparsers(dest="diagnostic", required=True, title="diagnostics")
    for diagnostic in DIAGNOSTICS:
        diagnostic.add_parser(subparsers)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main())
