"""Helpers for the fleet tests and their benchmark: HAProxy in front of real `uss-serve --replica` processes,
and a crowd of real `uss-robot` clients (image folders looped at 10 Hz) driven through it, each with its own
JSON-lines log to read what happened when."""

from __future__ import annotations

import json
import shutil
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
from PIL import Image
from server_harness import free_port
from uss_client.robot import main as robot_main

from uss_serve.haproxy_config import Replica, render

HAPROXY = shutil.which("haproxy")
HW = (96, 128)  # frame (H, W) of the robots' image folders


class Balancer:
    """HAProxy in the foreground with a rendered configuration; ready once it answers health through a replica."""

    def __init__(self, replicas: list[Replica], tmp: Path) -> None:
        self.port = free_port()
        self.config = tmp / "haproxy.cfg"
        self.config.write_text(render(replicas, f"127.0.0.1:{self.port}"))
        self.proc: subprocess.Popen | None = None

    @property
    def http(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def __enter__(self) -> Balancer:
        self.proc = subprocess.Popen([HAPROXY, "-db", "-f", str(self.config)], stdout=subprocess.DEVNULL)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{self.http}/v2/health/ready", timeout=2).status_code == 200:
                    time.sleep(1.5)  # every replica's first health check has passed (inter 500 ms, rise 1)
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        self.__exit__()
        raise RuntimeError("haproxy did not come up")

    def __exit__(self, *exc) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(timeout=10)


def image_folders(root: Path, views: int, frames: int = 20) -> list[str]:
    """uss-robot arguments for one folder of smooth random PNG frames per view, looped."""
    args = []
    rng = np.random.default_rng(0)
    for v in range(views):
        folder = root / f"view{v}"
        folder.mkdir(parents=True, exist_ok=True)
        for i in range(frames):
            coarse = rng.integers(0, 256, (HW[0] // 8 + 1, HW[1] // 8 + 1, 3), dtype=np.uint8)
            Image.fromarray(coarse).resize((HW[1], HW[0]), Image.BILINEAR).save(folder / f"{i:03d}.png")
        args += ["--input", str(folder)]
    return ["--source", "images", "--loop", *args]


@dataclass
class RobotRun:
    """One uss-robot's log, read back: its steps, its events, and which session (so which replica) it was on."""

    records: list[dict] = field(default_factory=list)

    @classmethod
    def read(cls, path: Path) -> RobotRun:
        lines = path.read_text().splitlines() if path.exists() else []
        return cls([json.loads(line) for line in lines if line.endswith("}")])

    def results(self) -> list[dict]:
        return [r for r in self.records if r["kind"] == "step" and r["outcome"] == "result"]

    def events(self, kind: str) -> list[dict]:
        return [r for r in self.records if r["kind"] == "event" and r["event"] == kind]

    def replica_at(self, t: float) -> str | None:
        """The replica of the last result before monotonic time t."""
        before = [r for r in self.results() if r["t"] <= t]
        return before[-1]["session"].split("-")[0] if before else None

    def summary(self) -> dict:
        return next(r for r in self.records if r["kind"] == "summary")


class Robots:
    """`count` uss-robot clients in threads (uss-robot's own main, so its watchdog, reconnect and logs), all
    streaming through `url` for `seconds`; `logs[i]` is robot i's log."""

    def __init__(self, url: str, count: int, image_args: list[str], tmp: Path, seconds: float) -> None:
        self.logs = [tmp / f"robot{i}.jsonl" for i in range(count)]
        flags = f"--point 64,48 --rate 10 --duration {seconds} --print-every 0 --reply-timeout 1".split()
        self.argv = [["--server", url, *image_args, *flags, "--log-file", str(log)] for log in self.logs]
        self.codes: list[int | None] = [None] * count
        self.threads = [threading.Thread(target=self._run, args=(i,), daemon=True) for i in range(count)]

    def _run(self, i: int) -> None:
        self.codes[i] = robot_main(self.argv[i])

    def start(self) -> Robots:
        for t in self.threads:
            t.start()
            time.sleep(0.05)  # one after another, so that leastconn sees each robot's WebSocket
        return self

    def join(self, timeout: float) -> list[int | None]:
        for t in self.threads:
            t.join(timeout)
        return self.codes

    def runs(self) -> list[RobotRun]:
        return [RobotRun.read(log) for log in self.logs]

    def wait_streaming(self, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if all(len(run.results()) >= 5 for run in self.runs()):
                return
            time.sleep(0.1)
        raise RuntimeError("the robots did not all stream within the timeout")
