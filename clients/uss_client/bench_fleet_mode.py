"""`uss-bench --rate` / `--find-capacity`: checks the fleet flags, runs one fleet or the capacity search against
the server, and builds the report (bench_fleet_report.py writes it).

The capacity search is compared with what a user would otherwise do: docs/FLEET.md's rule of thumb, one
closed-loop stream's steps per second divided by the control rate, measured in the same run just before it.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from typing import Any

from uss_client.bench_capacity import find_capacity
from uss_client.bench_fleet import run_fleet
from uss_client.bench_fleet_report import fleet_goals, progress_line, summarise_trial
from uss_client.bench_load import bench_prompt, run_ws
from uss_client.bench_target import Target, load_after, open_target, report_head

FLEET_RATE_HZ = 10.0  # the robot client's control rate (uss-robot --rate)
FLEET_PROMPT = "box"  # after the first frame a step costs the same for every prompt type


def is_fleet(args: argparse.Namespace) -> bool:
    return args.rate is not None or args.find_capacity


def _positive(value: float | None, flag: str, unit: str) -> None:
    if value is not None and not (math.isfinite(value) and value > 0):
        raise ValueError(f"{flag} must be > 0 {unit}, got {value:g}")


def check_fleet_args(args: argparse.Namespace) -> None:
    """Refuse, by name, what the fleet mode cannot do or what makes no sense for it."""
    _positive(args.rate, "--rate", "Hz (frames per second per robot)")
    if args.transport not in (None, "ws"):
        raise ValueError(
            f"--rate and --find-capacity drive robots over WebSocket only (one in flight per robot, newest frame "
            f"wins), got --transport {args.transport}: give --transport ws or leave it out"
        )
    if args.prompt == "all":
        raise ValueError(
            f"--rate runs one prompt type per fleet: give --prompt {{text,point,box,mask}} (default {FLEET_PROMPT})"
        )
    if args.rounds != 1:
        raise ValueError(f"--rounds applies to the FPS benchmark, not to --rate (got --rounds {args.rounds})")
    if args.streams is not None and args.streams < 1:
        raise ValueError(f"--streams must be >= 1, got {args.streams}")
    _positive(args.seconds, "--seconds", "seconds")
    if not (math.isfinite(args.warmup) and args.warmup >= 0):
        raise ValueError(f"--warmup must be >= 0 seconds, got {args.warmup:g}")
    _positive(args.deadline, "--deadline", "seconds")
    _positive(args.max_p99_ms, "--max-p99-ms", "milliseconds")
    _positive(args.capacity_budget, "--capacity-budget", "seconds")


def _closed_loop_estimate(args: argparse.Namespace, target: Target, prompt: dict, rate: float) -> dict[str, Any]:
    """One stream stepping as fast as its replies come: docs/FLEET.md's robots-per-replica estimate."""
    streams, seconds = run_ws(target.ws_url, args.token, prompt, target.frames, 1, args.warmup, args.seconds)
    fps = streams[0].steps / seconds if seconds > 0 else 0.0
    return {"fps": round(fps, 3), "robots": round(fps / rate, 3), "errors": streams[0].errors[:10]}


def run_fleet_bench(args: argparse.Namespace) -> dict[str, Any]:
    check_fleet_args(args)
    rate = args.rate or FLEET_RATE_HZ
    max_p99_ms = args.max_p99_ms or args.deadline * 1000.0
    target = open_target(args)
    max_sessions = int(target.metadata.get("limits", {}).get("max_sessions") or 0) or None
    if args.streams is not None and max_sessions is not None and args.streams > max_sessions:
        raise ValueError(f"--streams {args.streams}: the server holds at most {max_sessions} sessions (--max-sessions)")
    kind = args.prompt or FLEET_PROMPT
    prompt = bench_prompt(kind, target.size)

    def trial(robots: int) -> dict[str, Any]:
        run = run_fleet(
            target.ws_url, args.token, prompt, target.frames, robots, rate, args.warmup, args.seconds, args.deadline
        )
        summary = summarise_trial(run, max_p99_ms)
        print(progress_line(summary), file=sys.stderr, flush=True)
        return summary

    capacity = None
    if args.find_capacity:
        began = time.monotonic()
        estimate = _closed_loop_estimate(args, target, prompt, rate)
        limit = args.streams or max_sessions or 64
        left = args.capacity_budget - (time.monotonic() - began)
        search = find_capacity(trial, limit, left, args.warmup + args.seconds + 1.0)
        trials = search.trials
        capacity = {
            "robots": search.capacity,
            "first_failing": search.first_failing,
            "stopped": search.stopped,
            "limit": limit,
            "limit_from": "--streams" if args.streams else "the server's --max-sessions",
            "elapsed_s": search.elapsed_s,
            "estimate": {
                **estimate,
                "ratio": round(search.capacity / estimate["robots"], 3) if estimate["robots"] > 0 else None,
            },
        }
    else:
        trials = [trial(args.streams or 1)]
    return {
        **report_head(args, target),
        "mode": "fleet",
        "settings": {
            "rate_hz": rate,
            "deadline_s": args.deadline,
            "max_p99_ms": max_p99_ms,
            "prompt": kind,
            "seconds": args.seconds,
            "warmup": args.warmup,
            "size": args.size,
            "jpeg": args.jpeg,
            "jpeg_quality": args.jpeg_quality,
            "find_capacity": args.find_capacity,
            "capacity_budget_s": args.capacity_budget if args.find_capacity else None,
        },
        "trials": trials,
        "capacity": capacity,
        "goals": fleet_goals(trials, rate),
        "load_average_after": load_after(),
    }
