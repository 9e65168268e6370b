"""Prometheus metrics of one server (its own registry, so several apps in one process never collide)."""

from __future__ import annotations

from prometheus_client import CONTENT_TYPE_LATEST as CONTENT_TYPE  # noqa: N811
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from uss_client.protocol import TIMING_FIELDS

__all__ = ["Metrics", "CONTENT_TYPE"]

# Step phases are milliseconds to seconds: 1 ms .. 10 s, denser where CPU/GPU steps land (10-300 ms).
_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.02, 0.035, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.5, 0.75, 1.0, 2.0, 5.0, 10.0)


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter(
            "uss_requests_total", "Messages handled, by transport and type", ["transport", "type"], registry=r
        )
        self.errors = Counter("uss_errors_total", "Error replies, by code", ["code"], registry=r)
        self.sessions = Gauge("uss_sessions", "Sessions held now", registry=r)
        self.sessions_created = Counter("uss_sessions_created_total", "Sessions opened", registry=r)
        self.sessions_expired = Counter("uss_sessions_expired_total", "Sessions ended by the idle timeout", registry=r)
        self.connections = Gauge("uss_ws_connections", "Open WebSocket connections", registry=r)
        self.queue_depth = Gauge("uss_queue_depth", "Jobs waiting for the inference worker", registry=r)
        self.dropped = Counter(
            "uss_frames_dropped_total", "Step frames dropped because a newer one arrived", registry=r
        )
        self.fallbacks = Counter(
            "uss_fallback_total", "Steps that used the previous plan (all presence < 0.5)", registry=r
        )
        self.step_seconds = Histogram(
            "uss_step_phase_seconds", "Step latency by phase", ["phase"], buckets=_BUCKETS, registry=r
        )
        self.batch_size = Histogram(
            "uss_batch_size", "Sessions stepped per graph call", buckets=(1, 2, 3, 4, 6, 8, 12, 16, 32, 64), registry=r
        )
        self.ready = Gauge("uss_ready", "1 once the model is loaded and warmed up", registry=r)

    def observe_timing(self, timing_ms: dict[str, float]) -> None:
        for name in TIMING_FIELDS:
            if name in timing_ms:
                self.step_seconds.labels(phase=name.removesuffix("_ms")).observe(timing_ms[name] / 1000.0)

    def render(self) -> bytes:
        return generate_latest(self.registry)
