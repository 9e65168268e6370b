"""The load `uss-bench` puts on a server: K robot sessions stepping as fast as their replies come back.

Each stream is one session that sends its next step when the previous reply arrives (one in flight, like
`uss-robot`), cycling through a few pre-encoded frame sets so that the client spends no CPU on encoding
during the window (on a 2-core loopback test the client shares the cores with the server). Streams warm up
together; a step counts when its reply arrives inside the window (completions per second). Latency is the
client's own clock from send to reply.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from uss_client import protocol as P
from uss_client.connection import Opening, SessionClient
from uss_client.http_client import HttpSessionClient
from uss_client.jpeg import JpegEncoder

DISTINCT_FRAMES = 8  # frame sets cycled through (JPEG decode cost depends on content)
TEXT_PROMPT = "the person in the red shirt"


# --- inputs ---------------------------------------------------------------------------------------------------


def synthetic_frames(views: int, size: tuple[int, int], count: int = DISTINCT_FRAMES, seed: int = 0) -> list:
    """`count` sets of `views` uint8 RGB frames [H, W, 3]: smooth colour fields with a person-sized blob, so
    that JPEG sizes and decode times resemble camera frames rather than noise."""
    w, h = size
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    sets = []
    for i in range(count):
        views_out = []
        for v in range(views):
            base = np.stack([xx / w * 255, yy / h * 255, np.full_like(xx, 40.0 * v)], axis=-1)
            cx, cy = w * (0.35 + 0.3 * rng.random()), h * 0.55
            blob = np.exp(-(((xx - cx) / (0.08 * w)) ** 2 + ((yy - cy) / (0.3 * h)) ** 2))[..., None]
            colour = np.array([200, 30 + 20 * i % 200, 40], np.float32)
            noise = rng.normal(0, 6, (h, w, 3)).astype(np.float32)
            views_out.append(np.clip(base * (1 - blob) + colour * blob + noise, 0, 255).astype(np.uint8))
        sets.append(views_out)
    return sets


def encode_sets(sets: list[list[np.ndarray]], jpeg: JpegEncoder | None) -> list[list[np.ndarray | bytes]]:
    if jpeg is None:
        return [list(views) for views in sets]
    return [[jpeg.encode(f) for f in views] for views in sets]


def bench_prompt(kind: str, size: tuple[int, int]) -> dict[str, Any]:
    """A prompt of each type on view 0 around the frames' central blob."""
    w, h = size
    if kind == "text":
        return P.text_prompt(TEXT_PROMPT)
    if kind == "point":
        return P.point_prompt(w * 0.5, h * 0.55)
    if kind == "box":
        return P.box_prompt(w * 0.38, h * 0.2, w * 0.62, h * 0.9)
    if kind == "mask":
        mask = np.zeros((h, w), np.uint8)
        mask[int(h * 0.2) : int(h * 0.9), int(w * 0.4) : int(w * 0.6)] = 1
        return P.mask_prompt(mask)
    raise ValueError(f"--prompt must be one of {', '.join(P.PROMPT_TYPES)} or all, got {kind!r}")


# --- measurements -----------------------------------------------------------------------------------------------


@dataclass
class StreamStats:
    latencies_ms: list[float] = field(default_factory=list)
    timings: list[dict[str, float]] = field(default_factory=list)
    steps: int = 0  # results inside the window
    dropped: int = 0  # dropped notices inside the window
    errors: list[str] = field(default_factory=list)
    server_dropped: int = 0  # the session's own count at its last reply


@dataclass
class Window:
    opens: float  # time.monotonic()
    closes: float

    def holds(self, answered: float) -> bool:
        return self.opens <= answered <= self.closes


def _account(stats: StreamStats, window: Window, sent: float, answered: float, reply: dict[str, Any]) -> None:
    kind = reply.get(P.F_TYPE)
    if not window.holds(answered):
        return
    if kind == P.RESULT:
        stats.steps += 1
        stats.latencies_ms.append((answered - sent) * 1000.0)
        stats.timings.append(dict(reply.get(P.R_TIMING, {})))
        stats.server_dropped = int(reply.get(P.R_DROPPED, 0))
    elif kind == P.DROPPED:
        stats.dropped += 1


async def _ws_stream(
    url: str, token: str | None, prompt: dict, frames: list, window: Window, ready: Callable[[], None]
) -> StreamStats:
    stats = StreamStats()
    client = SessionClient(url, token, reply_timeout=60.0, max_outage=5.0)
    try:
        await client.open(Opening(prompt, frames[0], time.monotonic()))
        ready()
        i = 1
        while time.monotonic() < window.closes:
            sent = time.monotonic()
            outcome = await client.step(frames[i % len(frames)], sent)
            answered = time.monotonic()
            i += 1
            if outcome.kind in ("result", "dropped"):
                _account(stats, window, sent, answered, outcome.reply)
            else:
                stats.errors.append(f"{outcome.kind}: {outcome.note}")
    except Exception as exc:  # noqa: BLE001 - reported in the results, the other runs go on
        stats.errors.append(f"{type(exc).__name__}: {exc}")
        ready()
    finally:
        await client.close()
    return stats


def run_ws(
    url: str, token: str | None, prompt: dict, frames: list, streams: int, warmup: float, seconds: float
) -> list[StreamStats]:
    """K WebSocket sessions in one event loop; the window opens `warmup` s after the last session started."""

    async def main() -> list[StreamStats]:
        window = Window(float("inf"), float("inf"))
        started = 0

        def ready() -> None:
            nonlocal started
            started += 1
            if started == streams:
                _open_window(window, warmup, seconds)

        tasks = [asyncio.create_task(_ws_stream(url, token, prompt, frames, window, ready)) for _ in range(streams)]
        return list(await asyncio.gather(*tasks))

    return asyncio.run(main())


def run_http(
    url: str, token: str | None, prompt: dict, frames: list, streams: int, warmup: float, seconds: float
) -> list[StreamStats]:
    """K HTTP sessions, one thread and one keep-alive connection each."""
    window = Window(float("inf"), float("inf"))
    barrier = threading.Barrier(streams, action=lambda: _open_window(window, warmup, seconds))
    results = [StreamStats() for _ in range(streams)]

    def stream(stats: StreamStats) -> None:
        client = HttpSessionClient(url, token, timeout=60.0)
        try:
            try:
                client.start(prompt, frames[0], time.monotonic())
            finally:
                barrier.wait(timeout=120)
            i = 1
            while time.monotonic() < window.closes:
                sent = time.monotonic()
                reply = client.step(frames[i % len(frames)], sent)
                _account(stats, window, sent, time.monotonic(), reply)
                i += 1
        except Exception as exc:  # noqa: BLE001 - reported in the results
            stats.errors.append(f"{type(exc).__name__}: {exc}")
        finally:
            try:
                client.close()
            except Exception:  # noqa: BLE001 - the session expires on its own
                pass

    threads = [threading.Thread(target=stream, args=(s,), daemon=True) for s in results]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return results


def _open_window(window: Window, warmup: float, seconds: float) -> None:
    window.opens = time.monotonic() + warmup
    window.closes = window.opens + seconds
