"""Build the evaluation figures a model file carries (`uss-export --evaluation`) from pooled uss-eval tables.

    python scripts/evaluation_metadata.py --model runs/eval/summary.json \
        --ablation "memory 0 at inference (same weights)=runs/eval_mem0/summary.json" \
        --baselines-from uss_serve/models/uss-tiny.onnx --lineage "uss-train --recipe tiny" --out ev.json

--model and --ablation take `uss-eval-summary --out` JSON (scripts/evaluate_model.sh writes one). The
baselines (teacher, CSRT, standing still) do not depend on the model, so they are carried over from a model
file that already holds them, measured on the same held-out seeds, rather than rerun.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

BASELINES = ("teacher", "csrt", "still")


def cells(summary: Path) -> dict[str, dict]:
    """`uss-eval-summary` rows keyed SPLIT_PROMPT, in the keys the model metadata uses."""
    rows = json.loads(summary.read_text())
    labels = {row["label"] for row in rows}
    if len(labels) != 1:
        raise ValueError(f"{summary}: expected the cells of one model, got labels {sorted(labels)}")
    return {
        f"{row['split']}_{row['prompt']}": {
            "split": row["split"],
            "prompt": row["prompt"],
            "episodes": row["episodes"],
            "seeds": row["seeds"],
            "SR": row["SR"],
            "SR_ci95": row["SR_ci95"],
            "TR": row["TR"],
            "CR": row["CR"],
            "outcomes": row["outcomes"],
        }
        for row in rows
    }


def baselines_of(model: Path) -> dict[str, dict]:
    import onnx  # the exporter's dependency; only this option needs it

    props = {p.key: p.value for p in onnx.load(str(model), load_external_data=False).metadata_props}
    evaluation = json.loads(props["uss"])["provenance"].get("evaluation", {})
    missing = [name for name in BASELINES if name not in evaluation]
    if missing:
        raise ValueError(f"{model}: its evaluation lacks the baselines {', '.join(missing)}")
    return {name: evaluation[name] for name in BASELINES}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", type=Path, required=True, help="uss-eval-summary JSON of the model's cells")
    p.add_argument(
        "--ablation",
        action="append",
        default=[],
        metavar="NAME=SUMMARY.json",
        help="an ablation's cells under NAME (repeatable)",
    )
    p.add_argument(
        "--baselines-from",
        type=Path,
        default=None,
        help="a .onnx model file whose evaluation holds the teacher, CSRT and standing-still figures",
    )
    p.add_argument("--lineage", action="append", default=[], help="how the model was made, one line each")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    try:
        evaluation = {
            "how": "uss-eval through uss-serve (model) or in-process (baselines), held-out seeds from 1000000, "
            "3 views, 128 px; scripts/evaluate_model.sh",
            "lineage": args.lineage,
            "model": cells(args.model),
            "ablations": {},
        }
        for item in args.ablation:
            name, sep, path = item.partition("=")
            if not sep:
                raise ValueError(f"--ablation {item!r}: expected NAME=SUMMARY.json")
            evaluation["ablations"][name] = cells(Path(path))
        if args.baselines_from is not None:
            evaluation.update(baselines_of(args.baselines_from))
    except (OSError, ValueError, KeyError, json.JSONDecodeError) as exc:
        print(f"evaluation_metadata: error: {exc}", file=sys.stderr)
        return 2
    args.out.write_text(json.dumps(evaluation, indent=1))
    print(f"evaluation_metadata: {len(evaluation['model'])} cells -> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
