"""The inference worker: the one thread that runs the graphs, and its job queue.

Decode, preprocess, the ONNX graphs and postprocess all run here, so the event loop keeps answering pings,
health checks and other clients while a step runs, and ONNX Runtime's intra-op threads (--threads) are the
whole CPU budget. With batch_max > 1 the worker takes the step jobs of several sessions that are waiting
together and runs the step graph once on their stacked feeds (batch axis 0).

Every job's outcome (result or exception) is handed back to the event loop that submitted it; at shutdown
the jobs still queued are answered `not_ready`, so no request waits forever.
"""

from __future__ import annotations

import asyncio
import collections
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from uss_client.protocol import ProtocolError

from uss_serve.engine import Engine
from uss_serve.metrics import Metrics
from uss_serve.step_parsing import StepRequest
from uss_serve.track_state import Prepared, TrackState


@dataclass
class _Job:
    fn: Callable[[], Any] | None  # a plain call (start, re-prompt, reset) ...
    state: TrackState | None = None  # ... or a step of this session's state
    request: StepRequest | None = None
    future: asyncio.Future = field(default=None)  # type: ignore[assignment]
    loop: asyncio.AbstractEventLoop = field(default=None)  # type: ignore[assignment]

    def resolve(self, result: Any = None, error: BaseException | None = None) -> None:
        def set_() -> None:
            if self.future.done():  # the waiting request was cancelled (client gone)
                return
            if error is not None:
                self.future.set_exception(error)
            else:
                self.future.set_result(result)

        self.loop.call_soon_threadsafe(set_)


class InferenceWorker:
    """The inference thread. Jobs run in submission order, except that a batch gathers waiting steps."""

    def __init__(self, engine: Engine, metrics: Metrics, batch_max: int = 1) -> None:
        self.engine = engine
        self.metrics = metrics
        self.batch_max = batch_max
        self._jobs: collections.deque[_Job] = collections.deque()
        self._cv = threading.Condition()
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="uss-inference", daemon=True)
        self._thread.start()

    def submit(
        self, fn: Callable[[], Any] | None = None, state: TrackState | None = None, request: StepRequest | None = None
    ) -> asyncio.Future:
        """Queue fn() or a step of `state` on `request`; the future resolves on the calling event loop."""
        loop = asyncio.get_running_loop()
        job = _Job(fn, state, request, loop.create_future(), loop)
        with self._cv:
            if self._stop:
                raise ProtocolError("not_ready", "the server is shutting down")
            self._jobs.append(job)
            self.metrics.queue_depth.set(len(self._jobs))
            self._cv.notify()
        return job.future

    @property
    def depth(self) -> int:
        return len(self._jobs)

    def stop(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify()
        self._thread.join(timeout=30)

    def _take(self) -> list[_Job]:
        """The next job; when it is a step and batching is on, the other waiting steps with it."""
        with self._cv:
            while not self._jobs and not self._stop:
                self._cv.wait()
            if self._stop:
                return []
            first = self._jobs.popleft()
            batch = [first]
            if first.fn is None and self.batch_max > 1:
                rest = collections.deque()
                while self._jobs and len(batch) < self.batch_max:
                    job = self._jobs.popleft()
                    (batch if job.fn is None else rest).append(job)
                self._jobs.extendleft(reversed(rest))  # other jobs keep their places
            self.metrics.queue_depth.set(len(self._jobs))
            return batch

    def _run(self) -> None:
        while True:
            batch = self._take()
            if not batch:
                break
            if batch[0].fn is not None:
                job = batch[0]
                try:
                    job.resolve(job.fn())
                except BaseException as exc:  # noqa: BLE001 - every failure goes back to its request
                    job.resolve(error=exc)
            else:
                self._run_steps(batch)
        with self._cv:  # answer what is left so no request waits forever
            for job in self._jobs:
                job.resolve(error=ProtocolError("not_ready", "the server is shutting down"))
            self._jobs.clear()

    def _run_steps(self, batch: list[_Job]) -> None:
        """Prepare each step, run the step graph once on all of them, finish each; a failure reaches only its own
        request, except a failing graph call, which every step of the batch shares."""
        prepared: list[tuple[_Job, Prepared]] = []
        for job in batch:
            try:
                prep = job.state.prepare(job.request)
                if prep.feeds is None:  # a session waiting for its target: answered without the graph
                    job.resolve(job.state.finish_waiting(prep))
                else:
                    prepared.append((job, prep))
            except BaseException as exc:  # noqa: BLE001
                job.resolve(error=exc)
        if not prepared:
            return
        try:
            t0 = time.perf_counter()
            outputs = self._step_graph([prep for _, prep in prepared])
            inference_s = time.perf_counter() - t0
            self.metrics.batch_size.observe(len(prepared))
        except BaseException as exc:  # noqa: BLE001
            for job, _ in prepared:
                job.resolve(error=exc)
            return
        for (job, prep), out in zip(prepared, outputs, strict=True):
            try:
                job.resolve(job.state.finish(prep, out, inference_s))
            except BaseException as exc:  # noqa: BLE001
                job.resolve(error=exc)

    def _step_graph(self, prepared: list[Prepared]) -> list[dict[str, np.ndarray]]:
        """One step-graph call on the feeds of several sessions (batch axis 1 each); each one's slice of it."""
        if len(prepared) == 1:
            return [self.engine.step(prepared[0].feeds)]
        names = prepared[0].feeds.keys()
        stacked = {n: np.concatenate([p.feeds[n] for p in prepared], axis=0) for n in names}
        out = self.engine.step(stacked)
        return [{k: v[i : i + 1] for k, v in out.items()} for i in range(len(prepared))]
