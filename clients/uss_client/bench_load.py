"""The load `uss-bench` puts on a server: K robot sessions stepping as fast as their replies come back.

Each stream is one session that sends its next step when the previous reply arrives (one in flight, like
`uss-robot`), cycling through a few pre-encoded frame sets so that the client spends no CPU on encoding
during the window (on a 2-core loopback test the client shares the cores with the server). Streams warm up
together; a step counts when its reply arrives inside the window (completions per second over the window's
actual length, see `Window`). Latency is the client's own clock from send to reply.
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
# How long a request waits for its reply before its stream gives up: a bound, not a figure. A start encodes the
# prompt and steps once, behind the previous session's last step: on two CPU cores the paper config's start
# takes about a minute.
REPLY_TIMEOUT_S = 300.0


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


class Window:
    """The measured window of one run, shared by its K streams.

    It opens `warmup` s after the last stream has started and closes once `seconds` have passed and every
    live stream has had `min_steps` replies inside it (so that a slow machine still gives percentiles worth
    the name), or at the latest after `cap` seconds. A reply counts when it arrives inside the window.
    """

    def __init__(self, streams: int, seconds: float, min_steps: int) -> None:
        self.seconds = seconds
        self.min_steps = min_steps
        self.cap = max(10 * seconds, seconds + 30)
        self.opens = float("inf")  # time.monotonic()
        self.closed_at: float | None = None
        self._counts = [0] * streams
        self._live = [True] * streams
        self._lock = threading.Lock()

    def open(self, warmup: float) -> None:
        self.opens = time.monotonic() + warmup

    def count(self, stream: int, answered: float) -> bool:
        with self._lock:
            if answered < self.opens or (self.closed_at is not None and answered > self.closed_at):
                return False
            self._counts[stream] += 1
            return True

    def retire(self, stream: int) -> None:
        """A stream that failed: the window no longer waits for its replies."""
        with self._lock:
            self._live[stream] = False

    def is_closed(self, now: float) -> bool:
        with self._lock:
            if self.closed_at is None and now >= self.opens + self.seconds:
                waiting = [c for c, live in zip(self._counts, self._live, strict=True) if live]
                if min(waiting, default=self.min_steps) >= self.min_steps or now >= self.opens + self.cap:
                    self.closed_at = now
            return self.closed_at is not None

    @property
    def length(self) -> float:
        """Seconds the window was open (once closed)."""
        return 0.0 if self.closed_at is None else self.closed_at - self.opens


def _account(stats: StreamStats, window: Window, stream: int, sent: float, answered: float, reply: dict) -> None:
    kind = reply.get(P.F_TYPE)
    if kind not in (P.RESULT, P.DROPPED) or not window.count(stream, answered):
        return
    if kind == P.RESULT:
        stats.steps += 1
        stats.latencies_ms.append((answered - sent) * 1000.0)
        stats.timings.append(dict(reply.get(P.R_TIMING, {})))
        stats.server_dropped = int(reply.get(P.R_DROPPED, 0))
    else:
        stats.dropped += 1


async def _ws_stream(
    url: str, token: str | None, prompt: dict, frames: list, window: Window, index: int, ready: Callable[[int], None]
) -> StreamStats:
    stats = StreamStats()
    client = SessionClient(url, token, reply_timeout=REPLY_TIMEOUT_S, max_outage=5.0)
    try:
        await client.open(Opening(prompt, frames[0], time.monotonic()))
        ready(index)
        i = 1
        while not window.is_closed(time.monotonic()):
            sent = time.monotonic()
            outcome = await client.step(frames[i % len(frames)], sent)
            answered = time.monotonic()
            i += 1
            if outcome.kind in ("result", "dropped"):
                _account(stats, window, index, sent, answered, outcome.reply)
            else:
                stats.errors.append(f"{outcome.kind}: {outcome.note}")
    except Exception as exc:  # noqa: BLE001 - reported in the results, the other runs go on
        stats.errors.append(f"{type(exc).__name__}: {exc}")
        window.retire(index)
        ready(index)
    finally:
        await client.close()
    return stats


def run_ws(
    url: str,
    token: str | None,
    prompt: dict,
    frames: list,
    streams: int,
    warmup: float,
    seconds: float,
    min_steps: int = 5,
) -> tuple[list[StreamStats], float]:
    """K WebSocket sessions in one event loop. Returns each stream's figures and the window's length (s)."""

    async def main() -> list[StreamStats]:
        started: set[int] = set()

        def ready(index: int) -> None:
            started.add(index)
            if len(started) == streams:
                window.open(warmup)

        tasks = [asyncio.create_task(_ws_stream(url, token, prompt, frames, window, i, ready)) for i in range(streams)]
        return list(await asyncio.gather(*tasks))

    window = Window(streams, seconds, min_steps)
    return asyncio.run(main()), window.length


def run_http(
    url: str,
    token: str | None,
    prompt: dict,
    frames: list,
    streams: int,
    warmup: float,
    seconds: float,
    min_steps: int = 5,
) -> tuple[list[StreamStats], float]:
    """K HTTP sessions, one thread and one keep-alive connection each; returns as `run_ws`."""
    window = Window(streams, seconds, min_steps)
    barrier = threading.Barrier(streams, action=lambda: window.open(warmup))
    results = [StreamStats() for _ in range(streams)]

    def stream(index: int) -> None:
        stats = results[index]
        client = HttpSessionClient(url, token, timeout=REPLY_TIMEOUT_S)
        try:
            try:
                client.start(prompt, frames[0], time.monotonic())
            finally:
                barrier.wait(timeout=120)
            i = 1
            while not window.is_closed(time.monotonic()):
                sent = time.monotonic()
                reply = client.step(frames[i % len(frames)], sent)
                _account(stats, window, index, sent, time.monotonic(), reply)
                i += 1
        except Exception as exc:  # noqa: BLE001 - reported in the results
            stats.errors.append(f"{type(exc).__name__}: {exc}")
            window.retire(index)
        finally:
            try:
                client.close()
            except Exception:  # noqa: BLE001 - the session expires on its own
                pass

    threads = [threading.Thread(target=stream, args=(i,), daemon=True) for i in range(streams)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return results, window.length
