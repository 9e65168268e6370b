"""What the operator console costs the control loop: one robot session's FPS with the console open on it in a
real headless Chromium, with the page's requests made by a plain HTTP poller instead (what the server serves
without the browser's own rendering, which on an operator's laptop does not share the server's cores), and with
no console, in interleaved rounds on one server.

    python benchmarks/bench_console.py [--model M] [--rounds 3] [--seconds 8] [--views-size 640x480]

The robot steps as fast as its replies come (one step in flight, JPEG frames of the given size, a box prompt),
the way `uss-bench --streams 1` does. With the console open, the browser shows that session (its state four
times a second and each newly stepped frame of every view). Prints FPS per round and the ratios to no console
(goal: >= 0.95). Needs the system's chromium and chromium-driver.
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import sys
import threading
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


class Poller:
    """The console page's requests without a browser: the session's state 4 times a second, and every view's
    image whenever a newer frame was stepped."""

    def __init__(self, base: str, session_id: str) -> None:
        import httpx

        self.client = httpx.Client(base_url=f"{base}/console/api/sessions/{session_id}")
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._poll, daemon=True)
        self.thread.start()

    def _poll(self) -> None:
        seq = None
        while not self.stop.wait(0.25):
            reply = self.client.get("")
            if reply.status_code != 200:  # the session has closed at the end of the run
                return
            detail = reply.json()
            if detail["result"] and detail["result"]["seq"] != seq:
                seq = detail["result"]["seq"]
                for view in range(len(detail["views"])):
                    self.client.get(f"/views/{view}")

    def close(self) -> None:
        self.stop.set()
        self.thread.join()
        self.client.close()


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

        metadata = httpx.get(server.http + P.HTTP_MODEL).json()
        jpeg = JpegEncoder(85, model_input=tuple(metadata["input_size"]))
        frames = encode_sets(synthetic_frames(metadata["views"], (width, height)), jpeg)
        browser = chromium()
        try:
            fps = {"closed": [], "browser": [], "poller": []}
            for round_ in range(args.rounds):
                for mode in fps:
                    pollers = []

                    def on_open(session_id: str, mode=mode, pollers=pollers) -> None:
                        browser.get(f"{server.http}/console#{session_id}" if mode == "browser" else "about:blank")
                        if mode == "poller":
                            pollers.append(Poller(server.http, session_id))

                    fps[mode].append(asyncio.run(_run(server.ws, frames, args.seconds, on_open)))
                    for poller in pollers:
                        poller.close()
                    print(f"round {round_ + 1} console {mode:8s}: {fps[mode][-1]:.1f} FPS", flush=True)
        finally:
            browser.quit()
    median = {mode: statistics.median(values) for mode, values in fps.items()}
    print(
        f"median FPS: no console {median['closed']:.1f}; console in Chromium on this machine {median['browser']:.1f} "
        f"({median['browser'] / median['closed']:.3f}x); its requests alone {median['poller']:.1f} "
        f"({median['poller'] / median['closed']:.3f}x)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
