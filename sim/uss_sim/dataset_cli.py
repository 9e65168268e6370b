"""`uss-sim-data`: write teacher-labelled episodes for training (one .npz per episode, see sim/README.md).

    uss-sim-data --split dt --episodes 300 --seed 0 --out data/sim --workers 2

The split's index is rewritten (atomically) after every episode, so a stopped run leaves a readable data
set; running the same command again skips the seeds its index already lists (same settings only).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import time
from pathlib import Path

from tqdm import tqdm

from .dataset import FORMAT_VERSION, episode_path, record_episode, write_episode
from .episodes import MAX_STEPS, SPLITS
from .sim_robot import SimRobot

_robot: SimRobot | None = None
_args: dict = {}


def _init_worker(args: dict) -> None:
    global _robot, _args
    _args = args
    _robot = SimRobot(
        views=args["views"], image_size=args["image_size"], max_steps=args["max_steps"], segment_views=True
    )


def _one(seed: int) -> tuple[int, str, int, str]:
    ep = record_episode(_robot, seed, _args["split"], _args["noise"])
    path = write_episode(episode_path(_args["out"], _args["split"], seed), ep)
    return seed, path.name, int(ep["frames"].shape[0]), json.loads(str(ep["meta"]))["outcome"]["outcome"]


def _write_index(out: Path, split: str, cfg: dict, rows: list[tuple[int, str, int, str]]) -> None:
    index = {
        "format_version": FORMAT_VERSION,
        **cfg,
        "episodes": [{"seed": s, "file": f, "steps": n, "outcome": o} for s, f, n, o in sorted(rows)],
    }
    path = out / f"index_{split}.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(index, indent=1))
    tmp.replace(path)  # atomic: readers never see a half-written index


def _done_rows(out: Path, split: str, cfg: dict) -> list[tuple[int, str, int, str]]:
    """Episodes a previous run with the same settings listed and whose files exist (to skip them)."""
    path = out / f"index_{split}.json"
    if not path.is_file():
        return []
    index = json.loads(path.read_text())
    keys = [k for k in cfg if k != "out"]  # the same folder may be named by another path
    settings = {k: index.get(k) for k in keys}
    if index.get("format_version") != FORMAT_VERSION or settings != {k: cfg[k] for k in keys}:
        raise SystemExit(
            f"uss-sim-data: error: {path} was written with other settings ({settings}); use another --out or remove it"
        )
    return [(r["seed"], r["file"], r["steps"], r["outcome"]) for r in index["episodes"] if (out / r["file"]).is_file()]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="uss-sim-data", description=__doc__.splitlines()[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--split", choices=SPLITS, default="dt")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0, help="episode i uses episode seed SEED + i")
    p.add_argument("--views", type=int, choices=(1, 3), default=3)
    p.add_argument("--image-size", type=int, default=128, help="render size, pixels (the model's input size)")
    p.add_argument("--max-steps", type=int, default=MAX_STEPS, help="episode cap, 0.1 s steps")
    p.add_argument(
        "--noise",
        type=float,
        default=0.3,
        help="command noise on the executed action (labels stay "
        "the teacher's), as a multiple of (0.25 m/s, 0.15 m/s, 0.3 rad/s)",
    )
    p.add_argument("--workers", type=int, default=1, help="processes (each renders on one core)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (logs of long runs)")
    args = p.parse_args(argv)
    if args.episodes < 1 or args.seed < 0 or args.workers < 1 or args.noise < 0:
        p.error("--episodes and --workers must be >= 1, --seed and --noise >= 0")
    cfg = {
        "split": args.split,
        "views": args.views,
        "image_size": args.image_size,
        "max_steps": args.max_steps,
        "noise": args.noise,
        "out": str(args.out),
    }
    args.out.mkdir(parents=True, exist_ok=True)
    rows = _done_rows(args.out, args.split, cfg)
    done = {r[0] for r in rows}
    seeds = [s for s in range(args.seed, args.seed + args.episodes) if s not in done]
    if done:
        print(f"uss-sim-data: {len(done)} episodes already in {args.out}, {len(seeds)} to write", file=sys.stderr)
    t0 = time.perf_counter()
    if args.workers == 1 or len(seeds) <= 1:
        _init_worker(cfg)
        it = map(_one, seeds)
        pool = None
    else:
        pool = mp.get_context("spawn").Pool(args.workers, initializer=_init_worker, initargs=(cfg,))
        it = pool.imap_unordered(_one, seeds)
    steps = 0  # written by this run
    try:
        bar = tqdm(it, total=len(seeds), desc=f"uss-sim-data {args.split}", unit="ep", disable=args.no_progress)
        for row in bar:
            rows.append(row)
            steps += row[2]
            _write_index(args.out, args.split, cfg, rows)
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    _write_index(args.out, args.split, cfg, rows)
    dt = time.perf_counter() - t0
    print(
        f"wrote {len(seeds)} episodes, {steps} steps in {dt:.0f} s ({steps / max(dt, 1e-9):.0f} steps/s) to "
        f"{args.out} ({len(rows)} listed in index_{args.split}.json)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
