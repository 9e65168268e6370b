"""`uss-train`: train a model from nothing by a named recipe, resumably, into one folder.

    uss-train --out runs/default                          # the embedded default's recipe (tiny)
    uss-train --out runs/short --set base.steps=1000      # the same with one field changed
    uss-train --list                                      # the recipes, and `--show` prints one as JSON

Stages, in order (each skipped when a rerun finds it done; a training stage resumes from its checkpoint):
data (the teacher's episodes), vision (the image encoder's released weights), base (imitation), then DAgger
rounds: dagger (the base model's rollouts through a real uss-serve, labelled by the teacher), final (from base, on
the teacher's episodes and those rollouts), dagger2 (the final model's rollouts), final2 (from final, on the
teacher's episodes and those); export (the last stage's model, OUT/export/uss-<config>.onnx).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from uss_serve.model_config import get_config

from .pipeline import STAGES, Machine, Pipeline
from .recipe import DEFAULT_RECIPE, RECIPES, check, get_recipe, override


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="uss-train",
        description=__doc__.split("\n\n")[0],
        epilog=__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--recipe", default=DEFAULT_RECIPE, help=f"recipe name (default {DEFAULT_RECIPE}; see --list)")
    p.add_argument("--out", type=Path, help="run folder; a rerun with the same recipe continues it")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="change one recipe field by dotted path, e.g. base.steps=1000 or objective.lambda_wm=0.2 (repeatable)",
    )
    p.add_argument("--until", choices=STAGES, default=None, help="stop after this stage")
    p.add_argument(
        "--device", default="cpu", help="training device: cpu, cuda or cuda:N (the simulator runs on the CPU)"
    )
    p.add_argument("--threads", type=int, default=2, help="torch threads, and simulator workers for the data")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (logs of long runs)")
    p.add_argument("--list", action="store_true", help="list the recipes and exit")
    p.add_argument("--show", action="store_true", help="print the recipe (with --set applied) as JSON and exit")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.list:
        for name, recipe in RECIPES.items():
            print(f"{name:12s} {recipe.description}")
        return 0
    if args.threads < 1:
        parser.error(f"--threads: expected >= 1, got {args.threads}")
    try:
        recipe = get_recipe(args.recipe)
        for assignment in args.overrides:
            recipe = override(recipe, assignment)
        cfg = get_config(recipe.model)
        check(recipe, cfg.vision.layers, cfg.memory_length)
    except (KeyError, ValueError) as exc:
        parser.error(str(exc.args[0] if isinstance(exc, KeyError) else exc))
    if args.show:
        print(json.dumps(recipe.to_dict(), indent=1))
        return 0
    if args.out is None:
        parser.error("--out: the run folder is required")
    machine = Machine(device=args.device, threads=args.threads, progress=not args.no_progress)
    try:
        model = Pipeline(recipe, args.out, machine).run(until=args.until)
    except (ValueError, FileNotFoundError, RuntimeError) as exc:
        print(f"uss-train: error: {exc}", file=sys.stderr)
        return 2
    if args.until in (None, "export"):
        print(f"uss-train: done; the model to serve is {model} (uss-serve --model {model})", file=sys.stderr)
    return 0


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    sys.exit(main())
