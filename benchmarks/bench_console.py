"""What the operator console costs the control loop: one robot session's FPS with the console open on it in a
real headless Chromium, and with no console, in interleaved rounds on one server.

    python benchmarks/bench_console.py [--model M] [--rounds 3] [--seconds 8] [--views-size 640x480]

The robot steps as fast as its replies come (one step in flight, JPEG frames of the given size, a box prompt),
the way `uss-bench --streams 1` does. With the console open, the browser shows that session (its state four
times a second and each newly stepped frame of every view). Prints FPS per round and the ratio open / closed
(goal: >= 0.95). Needs the system's chromium and chromium-driver.
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from browser_harness import chromium  # noqa: E402
from server_harness import ServerProcess  # noqa: E402
from uss_client import protocol as P  # noqa: E402
from uss_client.bench_load import encode_sets, synthetic_frames  # noqa: E402
from uss_client.connection import Opening, SessionClient  # noqa: E402
from uss_client.jpeg import JpegEncoder  # noqa: E402

from uss_serve.settings import DEFAULT_MODEL  # noqa: E402


async def _run(url: str, frames: list, seconds: float, on_open) -> float:
    """Steps per second of one session stepping as fast as replies come, after `on_open(session_id)`."""
    client = SessionClient(url, reply_timeout=10.0)
    await client.open(Opening(P.box_prompt(200, 100, 400, 400), frames[0], 0.0))
    on_open(client.session_id)
    await asyncio.sleep(2.0)  # the browser's page is loaded and polling before the window opens
    steps, t0, stamp = 0, time.perf_counter(), 0.0
    while time.perf_counter() - t0 < seconds:
        stamp += 0.1
        outcome = await client.step(frames[steps % len(frames)], stamp)
        steps += outcome.kind == "result"
    fps = steps / (time.perf_counter() - t0)
    await client.close()
    return fps


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--seconds", type=float, default=8.0, help="measured seconds per run")
    p.add_argument("--views-size", default="640x480", help="frame WIDTHxHEIGHT of every view")
    args = p.parse_args()
    width, height = map(int, args.views_size.split("x"))

    with ServerProcess(model=args.model, threads=0) as server:
        import httpx

        views = httpx.get(server.http + P.HTTP_MODEL).json()["views"]
        frames = encode_sets(synthetic_frames(views, (width, height)), JpegEncoder(85))
        browser = chromium()
        try:
            fps = {"closed": [], "open": []}
            for round_ in range(args.rounds):
                for mode in ("closed", "open"):

                    def on_open(session_id: str, mode=mode) -> None:
                        browser.get(f"{server.http}/console#{session_id}" if mode == "open" else "about:blank")

                    fps[mode].append(asyncio.run(_run(server.ws, frames, args.seconds, on_open)))
                    print(f"round {round_ + 1} console {mode:6s}: {fps[mode][-1]:.1f} FPS", flush=True)
        finally:
            browser.quit()
    closed, opened = statistics.median(fps["closed"]), statistics.median(fps["open"])
    print(f"median FPS: console closed {closed:.1f}, open {opened:.1f}; open / closed = {opened / closed:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
