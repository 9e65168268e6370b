"""The robot's own account of a run: per step, the round trip on its clock, the server's timing, and what the
robot was told; events (link down, resumed, re-created, watchdog stops); a summary at the end.

Lines go to the console (one per step, or every `every` steps) and, with a path, to a JSON-lines file:
    {"kind": "step", "t": monotonic s, "seq", "epoch", "timestamp", "session", "outcome", "rtt_ms", "server_timing",
     "waypoints", "presence", "velocity" (the server's), "told" (clamped and executed, or null), "fallback", "hold"}
    {"kind": "event", "t", "event", "message"}
    {"kind": "summary", ...}
Round trips are measured on the client's clock only (never by subtracting two machines' clocks).
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path
from typing import Any, TextIO

import numpy as np


def percentiles(values: list[float], qs=(50, 90, 99)) -> dict[str, float | None]:
    if not values:
        return {f"p{q}": None for q in qs}
    arr = np.asarray(values, np.float64)
    return {f"p{q}": round(float(np.percentile(arr, q)), 3) for q in qs}


def _plain(value: Any) -> Any:
    if isinstance(value, np.ndarray | np.generic):
        return value.tolist()
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


class RunLog:
    def __init__(self, path: Path | str | None = None, every: int = 1, console: TextIO | None = sys.stdout) -> None:
        if not isinstance(every, int) or every < 0:
            raise ValueError(f"--print-every must be an int >= 0 (0 = no step lines), got {every!r}")
        self.every = every
        self.console = console
        self._file = open(path, "w", encoding="utf-8") if path else None  # noqa: SIM115 - closed by close()
        self._lock = threading.Lock()  # events also come from the watchdog's thread
        self.rtts: list[float] = []
        self.outcomes: dict[str, int] = {}
        self.told = 0
        self.not_told = 0
        self.events: list[dict[str, Any]] = []

    def _write(self, record: dict[str, Any]) -> None:
        if self._file is not None:
            with self._lock:
                self._file.write(json.dumps(_plain(record)) + "\n")
                self._file.flush()

    def _say(self, text: str) -> None:
        if self.console is not None:
            with self._lock:
                print(text, file=self.console, flush=True)

    def step(
        self,
        outcome: str,
        seq: int | None,
        session: str | None,
        reply: dict[str, Any] | None = None,
        rtt_ms: float | None = None,
        told: tuple[float, float, float] | None = None,
        note: str = "",
    ) -> None:
        self.outcomes[outcome] = self.outcomes.get(outcome, 0) + 1
        if rtt_ms is not None and outcome == "result":
            self.rtts.append(rtt_ms)
        if outcome == "result":
            self.told += told is not None
            self.not_told += told is None
        reply = reply or {}
        timing = reply.get("server_timing", {})
        record = {
            "kind": "step",
            "t": time.monotonic(),
            "seq": seq,
            "epoch": reply.get("epoch"),
            "timestamp": reply.get("timestamp"),  # of the frames, source clock (simulated seconds in sim)
            "session": session,
            "outcome": outcome,
            "rtt_ms": None if rtt_ms is None else round(rtt_ms, 3),
            "server_timing": timing,
            "waypoints": reply.get("waypoints"),
            "presence": reply.get("presence"),
            "velocity": reply.get("velocity"),
            "told": told,
            "fallback": reply.get("fallback"),
            "hold": reply.get("hold"),  # why the server holds the robot at zero (protocol version 3), or None
            "dropped": reply.get("dropped"),
            "note": note,
        }
        self._write(record)
        n = sum(self.outcomes.values())
        if self.every and (n % self.every == 0 or outcome != "result"):
            if outcome == "result":
                presence = np.asarray(reply.get("presence", []), np.float64)
                cmd = "STOP (stale)" if told is None else "vx {:+.2f} vy {:+.2f} wz {:+.2f}".format(*told)
                self._say(
                    f"seq {seq:5d}  rtt {rtt_ms:6.1f} ms  server {timing.get('total_ms', 0):6.1f} ms "
                    f"(infer {timing.get('inference_ms', 0):5.1f})  presence {presence.max(initial=0):.2f}"
                    f"{'  FALLBACK' if reply.get('fallback') else ''}"
                    f"{'  HELD (' + reply['hold'] + ')' if reply.get('hold') else ''}  -> {cmd}"
                )
            else:
                self._say(f"seq {seq}  {outcome}: {note}")

    def event(self, kind: str, message: str, **fields: Any) -> None:
        record = {"kind": "event", "t": time.monotonic(), "event": kind, "message": message, **fields}
        with self._lock:
            self.events.append(record)
        self._write(record)
        self._say(f"[{kind}] {message}")

    def summary(self, **extra: Any) -> dict[str, Any]:
        summary = {
            "kind": "summary",
            "steps": dict(self.outcomes),
            "commands_executed": self.told,
            "replies_too_late_to_execute": self.not_told,
            "rtt_ms": percentiles(self.rtts),
            "events": {k: sum(e["event"] == k for e in self.events) for k in sorted({e["event"] for e in self.events})},
            **extra,
        }
        self._write(summary)
        rtt = summary["rtt_ms"]
        self._say(
            f"done: {summary['steps']}; round trip p50 {rtt['p50']} p90 {rtt['p90']} p99 {rtt['p99']} ms; "
            f"events {summary['events'] or 'none'}"
        )
        return summary

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
