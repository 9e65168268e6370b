"""A `uss-serve` process on this machine's loopback, for tools that drive a model through the real server
(the training recipe's DAgger round, closed-loop evaluation): started, waited for until ready, stopped.

    with LocalServer(Path("uss.onnx"), log=Path("serve.log")) as server:
        ...  # connect to server.ws_url
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LocalServer:
    """`uss-serve --model MODEL` on 127.0.0.1, its output in `log`; ready within `ready_timeout` seconds or an
    error naming the log."""

    def __init__(
        self,
        model: Path,
        log: Path,
        port: int | None = None,
        threads: int = 1,
        args: tuple[str, ...] = (),
        ready_timeout: float = 120.0,
    ):
        self.model, self.log, self.threads, self.args = model, log, threads, args
        self.port = port or free_port()
        self.ready_timeout = ready_timeout
        self.process: subprocess.Popen | None = None

    @property
    def ws_url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    @property
    def http_url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def __enter__(self) -> LocalServer:
        self.log.parent.mkdir(parents=True, exist_ok=True)
        command = [sys.executable, "-P", "-m", "uss_serve.cli", "--model", str(self.model), "--port", str(self.port)]
        command += ["--threads", str(self.threads), *self.args]
        with self.log.open("w") as out:
            self.process = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT, env=os.environ.copy())
        try:
            self._wait_ready()
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def _wait_ready(self) -> None:
        deadline = time.monotonic() + self.ready_timeout
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"uss-serve exited ({self.process.returncode}) before it was ready; see {self.log}")
            try:
                with urllib.request.urlopen(f"{self.http_url}/v2/health/ready", timeout=2):
                    return
            except OSError:
                time.sleep(0.5)
        raise RuntimeError(f"uss-serve was not ready within {self.ready_timeout:.0f} s; see {self.log}")

    def stop(self) -> None:
        if self.process is None or self.process.poll() is not None:
            return
        self.process.send_signal(signal.SIGTERM)
        try:
            self.process.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
