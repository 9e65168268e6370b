"""Server benchmarks (off by default: `pytest -m bench -s tests/server/test_step_latency_bench.py`).

Prints figures; asserts only that every step came back as a result. Numbers depend on the machine: compare
the ratios of one run (batched vs not), never against a fixed threshold."""

import threading
import time

import numpy as np
import pytest
from server_harness import ServerProcess, WsClient, make_frames, model_config, model_file
from uss_client import protocol as P

pytestmark = pytest.mark.bench

HW = (480, 640)  # a D455-like colour stream
STEPS = 40


def _run(srv: ServerProcess, sessions: int, views: int) -> tuple[float, list[float], list[dict]]:
    """Each session steps STEPS JPEG frames, waiting for each reply; returns (wall s, latencies ms, timings)."""
    frames = make_frames(views, 0, HW, jpeg_views=range(views))
    lat: list[float] = []
    timings: list[dict] = []
    lock = threading.Lock()

    def robot() -> None:
        with WsClient(srv) as ws:
            ws.request(P.start_message(P.box_prompt(200, 100, 400, 400), frames, 0.0))
            for i in range(1, STEPS + 1):
                t0 = time.perf_counter()
                reply = ws.request(P.step_message(frames, 0.1 * i, i, 0))
                assert reply["type"] == P.RESULT, reply
                with lock:
                    lat.append((time.perf_counter() - t0) * 1000)
                    timings.append(reply["server_timing"])

    threads = [threading.Thread(target=robot) for _ in range(sessions)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return time.perf_counter() - t0, lat, timings


def _report(name: str, wall: float, lat: list[float], timings: list[dict], sessions: int) -> None:
    med = {k: float(np.median([t[k] for t in timings])) for k in P.TIMING_FIELDS}
    p50, p90, p99 = np.percentile(lat, [50, 90, 99])
    print(
        f"\n{name}: {sessions * STEPS / wall:.1f} steps/s over {sessions} session(s); client round trip "
        f"p50 {p50:.1f} p90 {p90:.1f} p99 {p99:.1f} ms; server medians "
        + ", ".join(f"{k} {v:.2f}" for k, v in med.items())
    )


def test_step_latency_and_batching():
    views = model_config(model_file()).views
    with ServerProcess() as srv:
        _run(srv, 1, views)  # warm the connection path
        _report("1 session", *_run(srv, 1, views), 1)
        _report("3 sessions, --batch-max 1", *_run(srv, 3, views), 3)
    with ServerProcess("--batch-max", "3") as srv:
        _run(srv, 1, views)
        _report("3 sessions, --batch-max 3", *_run(srv, 3, views), 3)
