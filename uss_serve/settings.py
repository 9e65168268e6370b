"""Server settings: one frozen dataclass built by the CLI (or by tests) and handed to the app factory."""

from __future__ import annotations

import ipaddress
import os
import re
from dataclasses import dataclass
from pathlib import Path

from uss_serve.velocity import VelocityLimits

DEFAULT_MODEL = Path(__file__).parent / "models" / "uss-tiny.onnx"
# A replica's name is the prefix of its session ids, up to the first "-": the balancer routes on it.
REPLICA_NAME = re.compile(r"[a-z0-9]{1,32}")


@dataclass(frozen=True)
class Settings:
    """Everything `uss-serve` can be told. Field comments are the CLI's help texts."""

    model: Path = DEFAULT_MODEL  # main ONNX file (step graph); the text and prompt graphs sit beside it
    host: str = "127.0.0.1"  # address to bind
    port: int = 8000  # TCP port (0 = any free port)
    device: str = "cpu"  # cpu or cuda (ONNX Runtime's CUDA provider)
    threads: int = 0  # ONNX Runtime intra-op threads; 0 = number of CPU cores
    max_sessions: int = 16  # sessions held at once
    session_idle_timeout: float = 60.0  # seconds without a message before a session ends
    token: str | None = None  # bearer token every HTTP and WebSocket request must carry
    ssl_certfile: Path | None = None
    ssl_keyfile: Path | None = None
    max_payload_bytes: int = 32 * 1024 * 1024  # largest accepted message (three raw 1280x720 frames are 8.3 MB)
    batch_max: int = 1  # >1: step up to this many sessions in one batched graph call (GPU)
    drain_timeout: float = 10.0  # seconds a SIGTERM waits for clients to move elsewhere (0: exit at once)
    replica: str | None = None  # this server's name behind a balancer; session ids start with "NAME-"
    velocity: VelocityLimits = VelocityLimits()

    def __post_init__(self) -> None:
        if self.device not in ("cpu", "cuda"):
            raise ValueError(f"device must be 'cpu' or 'cuda', got {self.device!r}")
        checks = {
            "port": 0 <= self.port <= 65535,
            "threads": self.threads >= 0,
            "max_sessions": self.max_sessions >= 1,
            "session_idle_timeout": self.session_idle_timeout > 0,
            "max_payload_bytes": self.max_payload_bytes >= 1024,
            "batch_max": 1 <= self.batch_max <= 64,
            "drain_timeout": self.drain_timeout >= 0,
        }
        expected = {
            "port": "in 0..65535",
            "threads": ">= 0",
            "max_sessions": ">= 1",
            "session_idle_timeout": "> 0",
            "max_payload_bytes": ">= 1024",
            "batch_max": "in 1..64",
            "drain_timeout": ">= 0",
        }
        for name, ok in checks.items():
            if not ok:
                raise ValueError(f"{name} must be {expected[name]}, got {getattr(self, name)!r}")
        if (self.ssl_certfile is None) != (self.ssl_keyfile is None):
            raise ValueError("ssl_certfile and ssl_keyfile must be given together")
        if self.replica is not None and not REPLICA_NAME.fullmatch(self.replica):
            raise ValueError(f"replica must be 1-32 lowercase letters and digits, got {self.replica!r}")
        if self.token is not None and not self.token:
            raise ValueError("token must not be empty")

    @property
    def intra_op_threads(self) -> int:
        return self.threads or len(os.sched_getaffinity(0)) or 1

    @property
    def loopback_only(self) -> bool:
        """True when the bound address is reachable from this machine only."""
        if self.host == "localhost":
            return True
        try:
            return ipaddress.ip_address(self.host).is_loopback
        except ValueError:
            return False
