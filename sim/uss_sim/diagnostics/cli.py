"""`uss-sim-diagnose`: the diagnostics, one subcommand each.

uss-sim-diagnose degraded-teacher --sees front --aim-scale 0.33 --split dt --episodes 20
uss-sim-diagnose perception --model uss.onnx --data heldout --prompt box --out perception_box
uss-sim-diagnose labels --data heldout
"""

from __future__ import annotations

import argparse
import sys

from . import degraded_teacher, labels, perception

# Each adds its subcommand with add_parser(subparsers), whose `run` default takes the parsed arguments.
DIAGNOSTICS = (degraded_teacher, perception, labels)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="uss-sim-diagnose",
        description="Measurements that explain a model's uss-eval figures rather than produce them: what its "
        "perception gets right on recorded frames, and what each of its deficits costs a privileged teacher. "
        "None of them is a baseline.",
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
