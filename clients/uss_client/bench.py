"""`uss-bench`: frames per second per prompt type (the paper's FPS column) over HTTP and WebSocket.

    uss-bench --server http://127.0.0.1:8000 --prompt all --transport both --streams 1 --seconds 10 \\
              --jpeg --model uss_serve/models/uss-tiny.onnx --out bench-results

For every (transport, prompt type): K sessions step as fast as their replies come (bench_load.py), after a
warm-up; then the same model and frames run in-process through ONNX Runtime, in a process of the server
package's when it is installed here (bench_baseline.py), so the report gives the server's overhead as a ratio.
Writes bench.json, bench.md and bench.png to --out, and prints the Markdown table. Latency is the client's
clock; the phase breakdown is the server's `server_timing`.

    uss-bench --server http://127.0.0.1:8000 --rate 10 --streams 4 --jpeg          # a fleet of 4 robots
    uss-bench --server http://127.0.0.1:8000 --rate 10 --find-capacity --jpeg      # how many robots it holds

With --rate (or --find-capacity) the robots are open-loop instead: each sends frames at the control rate on its
own schedule over WebSocket, newest frame wins (bench_fleet.py), and the report gives each robot's achieved
rate, round trip, drops and deadline misses; --find-capacity searches for the most robots the server holds
(bench_capacity.py). Writes fleet.json, fleet.md and fleet.png. Exit status: 0 measured, 2 bad arguments or
no server, 3 every run failed.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

from uss_client import bench_fleet_report as fleet_report
from uss_client import protocol as P
from uss_client.bench_baseline import BaselineUnavailable, InProcessBaseline
from uss_client.bench_fleet_mode import FLEET_PROMPT, FLEET_RATE_HZ, is_fleet, run_fleet_bench
from uss_client.bench_fleet_report import HOLD_RATE_FRACTION
from uss_client.bench_load import bench_prompt, run_http, run_ws
from uss_client.bench_report import goals, markdown, ratios, summarise_baseline, summarise_run, write_outputs
from uss_client.bench_target import load_after, open_target, report_head
from uss_client.cli_format import HelpFormatter
from uss_client.jpeg import JpegUnavailable
from uss_client.watchdog import DEFAULT_DEADLINE_S


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="uss-bench",
        description="Measure uss-serve: FPS per prompt type over HTTP and WebSocket for K concurrent robot "
        "sessions, client-side latency percentiles, the server's phase breakdown, dropped frames, and the "
        "same model in-process as the baseline. With --rate: K robots open-loop at the control rate (each "
        "robot's achieved rate, round trip, drops and deadline misses); with --find-capacity: the most robots one "
        "server holds at that rate.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("--server", required=True, help="http://HOST:PORT (or ws://) of a running uss-serve")
    # The environment's token is read after parsing, never as the default: --help would print it.
    p.add_argument("--token", default=None, help=f"bearer token (default: ${P.TOKEN_ENV})")
    p.add_argument(
        "--prompt",
        default=None,
        choices=(*P.PROMPT_TYPES, "all"),
        help=f"prompt type(s) to measure (default: all; with --rate: {FLEET_PROMPT}, one type per fleet)",
    )
    p.add_argument(
        "--transport",
        default=None,
        choices=("http", "ws", "both"),
        help="transport(s) to measure (default: both; --rate and --find-capacity drive WebSocket only)",
    )
    p.add_argument(
        "--streams",
        type=int,
        default=None,
        help="concurrent robot sessions K (default 1; with --find-capacity the most robots tried, default the "
        "server's --max-sessions)",
    )
    p.add_argument(
        "--seconds", type=float, default=10.0, help="measured seconds (at least) per run (per trial with --rate)"
    )
    p.add_argument("--warmup", type=float, default=2.0, help="seconds stepped before each window opens")
    p.add_argument(
        "--min-steps",
        type=int,
        default=5,
        help="each window stays open until every stream has this many replies in it (FPS is over its real length)",
    )
    p.add_argument(
        "--rounds",
        type=int,
        default=1,
        help="repeat every run this many times, interleaved, and pool them (steadier on a shared machine)",
    )
    p.add_argument("--views", type=int, default=None, help="views per step (default: the server model's)")
    p.add_argument("--size", default="640x480", help="frame size WxH, pixels (D455 colour default)")
    p.add_argument("--jpeg", action="store_true", help="send JPEG frames (default: raw uint8 RGB)")
    p.add_argument("--jpeg-quality", type=int, default=85, help="with --jpeg")
    p.add_argument(
        "--model",
        type=Path,
        default=None,
        help="the server's model file, for the in-process baseline (default: the server package's embedded "
        "model, when it is the one the server runs)",
    )
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="ONNX Runtime threads of the baseline (default: the usable cores, as uss-serve's default)",
    )
    p.add_argument("--no-baseline", action="store_true", help="skip the in-process baseline")
    p.add_argument(
        "--out", type=Path, default=Path("bench-results"), help="folder for bench.json/.md/.png (fleet.* with --rate)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    fleet = p.add_argument_group(
        "fleet (robots open-loop at the control rate, over WebSocket; the in-process baseline and --rounds do "
        "not apply)"
    )
    fleet.add_argument(
        "--rate",
        type=float,
        default=None,
        help=f"each robot sends a frame every 1/HZ s on its own staggered schedule; a frame that falls due while "
        f"a reply is outstanding waits, and is dropped if a newer one comes first (default with --find-capacity: "
        f"{FLEET_RATE_HZ:g})",
        metavar="HZ",
    )
    fleet.add_argument(
        "--find-capacity",
        action="store_true",
        help="trials of 1, 2, 4, ... robots, then bisection: the most robots held at --rate (no errors, no "
        f"deadline misses, round trip p99 <= --max-p99-ms, every robot >= {HOLD_RATE_FRACTION * 100:g}%% of the rate)",
    )
    fleet.add_argument(
        "--deadline",
        type=float,
        default=DEFAULT_DEADLINE_S,
        help="seconds a reply may come after its frame's capture before the robot's watchdog would stop it",
    )
    fleet.add_argument(
        "--max-p99-ms", type=float, default=None, help="round-trip p99 a held fleet stays under (default: the deadline)"
    )
    fleet.add_argument(
        "--capacity-budget",
        type=float,
        default=300.0,
        help="seconds --find-capacity may take; it stops before a trial that would overrun them",
    )
    return p


class Progress:
    """A time-based progress bar over the planned seconds on a terminal (tqdm when installed); one line per
    phase otherwise, so that a log file gets lines, not a bar redrawn four times a second."""

    def __init__(self, total_s: float, quiet: bool) -> None:
        self.quiet = quiet
        self.bar = None
        if not quiet and sys.stderr.isatty():
            try:
                from tqdm import tqdm

                self.bar = tqdm(
                    total=round(total_s, 1),
                    unit="s",
                    desc="uss-bench",
                    file=sys.stderr,
                    bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.0f}/{total:.0f} s {postfix}",
                )
            except ImportError:
                pass

    def phase(self, name: str, seconds: float):
        return _Phase(self, name, seconds)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


class _Phase:
    def __init__(self, progress: Progress, name: str, seconds: float) -> None:
        self.progress, self.name, self.seconds = progress, name, seconds
        self._stop = threading.Event()

    def __enter__(self) -> _Phase:
        bar = self.progress.bar
        if bar is None:
            if not self.progress.quiet:
                print(f"uss-bench: {self.name} ({self.seconds:g} s)", file=sys.stderr, flush=True)
            return self
        bar.set_postfix_str(self.name)
        self._start, self._base = time.monotonic(), bar.n

        def tick() -> None:
            while not self._stop.wait(0.25):
                done = min(time.monotonic() - self._start, self.seconds)
                bar.n = round(self._base + done, 1)
                bar.refresh()

        self._thread = threading.Thread(target=tick, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        bar = self.progress.bar
        if bar is not None:
            self._stop.set()
            self._thread.join()
            bar.n = round(self._base + self.seconds, 1)
            bar.refresh()


def run(args: argparse.Namespace) -> dict[str, Any]:
    """The FPS benchmark's report (run_fleet_bench's, with --rate or --find-capacity)."""
    if is_fleet(args):
        return run_fleet_bench(args)
    args.streams = 1 if args.streams is None else args.streams
    for name in ("streams", "rounds", "min_steps"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if not args.seconds > 0 or args.warmup < 0:
        raise ValueError(f"--seconds must be > 0 and --warmup >= 0, got {args.seconds} and {args.warmup}")
    target = open_target(args)
    prompts = list(P.PROMPT_TYPES) if args.prompt in (None, "all") else [args.prompt]
    transports = ["http", "ws"] if args.transport in (None, "both") else [args.transport]
    size, views, jpeg, frames = target.size, target.views, target.jpeg, target.frames

    baseline_obj, reason = None, None
    if args.no_baseline:
        reason = "--no-baseline"
    else:
        try:
            baseline_obj = InProcessBaseline(
                target.metadata["model"], views, size, jpeg.quality if jpeg else None, args.model, args.threads
            )
        except BaselineUnavailable as exc:
            reason = str(exc)
    per_run = args.warmup + args.seconds
    phases = len(prompts) * (len(transports) + (baseline_obj is not None)) * args.rounds
    progress = Progress(per_run * phases, args.quiet)
    # Interleaved: each prompt's transports and its baseline run back to back, round after round, and each
    # round starts one prompt type later, so that the load of a shared machine drifts into all of them alike
    # rather than into whichever always ran first.
    streams: dict[tuple[str, str], list] = {(t, k): [] for t in transports for k in prompts}
    measured: dict[tuple[str, str], float] = {(t, k): 0.0 for t in transports for k in prompts}  # window seconds
    base_results: dict[str, list] = {k: [] for k in prompts}
    try:
        for r in range(args.rounds):
            for kind in prompts[r % len(prompts) :] + prompts[: r % len(prompts)]:
                prompt = bench_prompt(kind, size)
                for transport in transports:
                    name = f"{transport} {kind}" + (f" (round {r + 1}/{args.rounds})" if args.rounds > 1 else "")
                    with progress.phase(name, per_run):
                        load = run_ws if transport == "ws" else run_http
                        url = target.ws_url if transport == "ws" else target.base
                        got, seconds = load(
                            url, args.token, prompt, frames, args.streams, args.warmup, args.seconds, args.min_steps
                        )
                    streams[transport, kind] += got
                    measured[transport, kind] += seconds
                if baseline_obj is not None:
                    with progress.phase(f"in-process {kind}", per_run):
                        try:
                            base_results[kind].append(baseline_obj.run(kind, args.seconds, args.warmup, args.min_steps))
                        except BaselineUnavailable as exc:  # the server runs go on; the report says why
                            baseline_obj.close()
                            baseline_obj, reason = None, str(exc)
    finally:
        progress.close()
        if baseline_obj is not None:
            baseline_obj.close()
    runs = [summarise_run(t, k, streams[t, k], measured[t, k], args.streams) for t in transports for k in prompts]
    baseline: dict[str, Any] = {"available": False, "reason": reason}
    if baseline_obj is not None:
        baseline = {
            "available": True,
            **baseline_obj.describe(),
            "runs": [summarise_baseline(k, base_results[k]) for k in prompts],
        }
    return {
        **report_head(args, target),
        "settings": {
            "streams": args.streams,
            "seconds": args.seconds,
            "warmup": args.warmup,
            "rounds": args.rounds,
            "min_steps": args.min_steps,
            "size": args.size,
            "jpeg": args.jpeg,
            "jpeg_quality": args.jpeg_quality,
        },
        "runs": runs,
        "baseline": baseline,
        "ratios": ratios(runs, baseline),
        "goals": goals(runs, baseline),
        "load_average_after": load_after(),
    }


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.token = args.token or os.environ.get(P.TOKEN_ENV)
    args.argv = argv
    try:
        report = run(args)
    except (ValueError, JpegUnavailable) as exc:
        print(f"uss-bench: error: {exc}", file=sys.stderr)
        return 2
    except (OSError, P.ProtocolError) as exc:
        print(f"uss-bench: error: cannot reach the server at {args.server}: {exc}", file=sys.stderr)
        return 2
    fleet = is_fleet(args)
    written = (fleet_report.write_outputs if fleet else write_outputs)(report, args.out)
    print((fleet_report.markdown if fleet else markdown)(report))
    print(
        f"uss-bench: wrote {', '.join(written.values())}" + (f"; plot {report['plot']}" if "plot" in report else ""),
        file=sys.stderr,
    )
    if fleet:
        return 0 if any(t["results"] for t in report["trials"]) else 3
    return 0 if any(r["steps"] for r in report["runs"]) else 3


if __name__ == "__main__":
    sys.exit(main())
