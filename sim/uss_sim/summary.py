"""`uss-eval-summary`: pool uss-eval reports run in blocks of seeds into one table (and a plot) per cell.

    uss-eval-summary default=runs/f1d_dt_box*.json csrt=runs/base_csrt_dt*.json --out dt_box --plot dt_box.png

Each argument is a uss-eval JSON report, optionally as LABEL=PATH (PATH may hold a glob). Reports with the
same label, split and prompt are one cell: their episodes are pooled (an episode seed counted twice is an
error, not a bigger sample), SR gets its Wilson 95% interval and TR stays step-weighted, as in `uss-eval`.
Why: ten episodes a run is what fits a two-core machine, and a figure is only worth comparing once the runs
behind it are pooled and its interval is shown.
"""

from __future__ import annotations

import argparse
import glob
import json
import sys
from dataclasses import dataclass
from pathlib import Path

from .episodes import SPLITS
from .metrics import EpisodeResult, SplitMetrics, aggregate
from .report_files import write_report


@dataclass(frozen=True)
class Cell:
    label: str
    split: str
    prompt: str
    metrics: SplitMetrics
    seeds: tuple[int, int]  # lowest and highest episode seed pooled
    files: int


def _expand(arg: str) -> tuple[str | None, list[Path]]:
    label, sep, pattern = arg.partition("=")
    if not sep:
        label, pattern = None, arg
    paths = sorted(Path(p) for p in glob.glob(pattern)) if any(c in pattern for c in "*?[") else [Path(pattern)]
    if not paths:
        raise ValueError(f"{arg}: no report matches {pattern!r}")
    for path in paths:
        if not path.is_file():
            raise ValueError(f"{arg}: no file at {str(path)!r} (expected a uss-eval .json report)")
    return label, paths


def _read(path: Path) -> dict:
    try:
        report = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a uss-eval JSON report ({exc})") from None
    missing = [k for k in ("policy", "split", "prompt", "episodes") if k not in report]
    if missing:
        raise ValueError(f"{path}: not a uss-eval JSON report (lacks {', '.join(missing)})")
    return report


def _episode(path: Path, row: dict) -> EpisodeResult:
    """One episode of a report: EvalReport.write stores each as `asdict(EpisodeResult)`, so this is its inverse."""
    try:
        result = EpisodeResult(**row)
    except TypeError as exc:
        raise ValueError(f"{path}: an episode is not a uss-eval episode record ({exc})") from None
    if result.seed is None:
        raise ValueError(f"{path}: an episode without its seed (pooling needs each episode's seed)")
    return result


def pool(args: list[str]) -> list[Cell]:
    """The cells named by `args` (LABEL=PATH or PATH), in the order they first appear."""
    episodes: dict[tuple[str, str, str], dict[int, EpisodeResult]] = {}
    files: dict[tuple[str, str, str], int] = {}
    for arg in args:
        label, paths = _expand(arg)
        for path in paths:
            report = _read(path)
            key = (label or report["policy"], report["split"], report["prompt"])
            cell = episodes.setdefault(key, {})
            files[key] = files.get(key, 0) + 1
            for e in report["episodes"]:
                result = _episode(path, e)
                if result.seed in cell:
                    raise ValueError(
                        f"{path}: episode seed {result.seed} of {'/'.join(key)} is already pooled "
                        "from another report (the same episode twice is not a bigger sample)"
                    )
                cell[result.seed] = result
    cells = [
        Cell(*key, aggregate(list(results.values())), (min(results), max(results)), files[key])
        for key, results in episodes.items()
    ]
    order = {split: i for i, split in enumerate(SPLITS)}  # STT, DT, AT; cells keep their order within a split
    return sorted(cells, key=lambda c: order.get(c.split, len(order)))


def table(cells: list[Cell]) -> str:
    lines = [
        "| label | split | prompt | episodes | seeds | SR % | SR 95% interval | TR % | CR % |",
        "| --- | --- | --- | ---: | --- | ---: | ---: | ---: | ---: |",
    ]
    for c in cells:
        m = c.metrics
        lines.append(
            f"| {c.label} | {c.split} | {c.prompt} | {m.episodes} | {c.seeds[0]}-{c.seeds[1]} | {m.sr:.1f} | "
            f"{m.sr_ci95[0]:.0f}-{m.sr_ci95[1]:.0f} | {m.tr:.1f} | {m.cr:.1f} |"
        )
    return "\n".join(lines) + "\n"


def plot(cells: list[Cell], path: str | Path, title: str = "") -> Path:
    """One panel per split: SR as a bar with its 95% interval, TR as a dot, one column per label and prompt."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise ValueError("--plot needs matplotlib (pip install matplotlib)") from None
    splits = list(dict.fromkeys(c.split for c in cells))
    columns = max(sum(c.split == split for c in cells) for split in splits)
    fig, axes = plt.subplots(
        1, len(splits), figsize=(1.5 + 0.7 * max(columns, 3) * len(splits), 4.2), squeeze=False, sharey=True
    )
    for ax, split in zip(axes[0], splits, strict=True):
        row = [c for c in cells if c.split == split]
        x = range(len(row))
        sr = [c.metrics.sr for c in row]
        err = [[c.metrics.sr - c.metrics.sr_ci95[0] for c in row], [c.metrics.sr_ci95[1] - c.metrics.sr for c in row]]
        ax.bar(x, sr, yerr=err, capsize=3, color="tab:blue", alpha=0.7, label="SR (95% interval)")
        ax.plot(x, [c.metrics.tr for c in row], "o", color="tab:orange", label="TR")
        ax.set_xticks(list(x), [f"{c.label}\n{c.prompt} ({c.metrics.episodes})" for c in row], fontsize=7, rotation=30)
        ax.set_title(split.upper())
        ax.set_ylim(0, 100)
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].set_ylabel("%")
    axes[0][-1].legend(fontsize=7, loc="upper right")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="uss-eval-summary",
        description="Pool uss-eval JSON reports (run in blocks of seeds) into one row per label, split and prompt: "
        "SR with its Wilson 95% interval, step-weighted TR, CR.",
    )
    p.add_argument(
        "reports",
        nargs="+",
        metavar="[LABEL=]REPORT.json",
        help="uss-eval reports; a glob is expanded; the label defaults to the report's policy",
    )
    p.add_argument("--out", default=None, help="also write the table to OUT.md and the cells to OUT.json")
    p.add_argument(
        "--plot", default=None, help="write a PNG: SR with its interval and TR per cell, one panel per split"
    )
    p.add_argument("--title", default="", help="title of the plot")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        cells = pool(args.reports)
        if args.plot:
            plot(cells, args.plot, args.title)
    except ValueError as exc:
        print(f"uss-eval-summary: error: {exc}", file=sys.stderr)
        return 2
    text = table(cells)
    print(text, end="")
    if args.out:
        rows = [
            {
                "label": c.label,
                "split": c.split,
                "prompt": c.prompt,
                "episodes": c.metrics.episodes,
                "seeds": list(c.seeds),
                "reports": c.files,
                "SR": round(c.metrics.sr / 100, 3),
                "SR_ci95": [round(v / 100, 3) for v in c.metrics.sr_ci95],
                "TR": round(c.metrics.tr / 100, 3),
                "CR": round(c.metrics.cr / 100, 3),
                "outcomes": {k: v for k, v in c.metrics.outcomes.items() if v},
            }
            for c in cells
        ]
        write_report(args.out, text, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
