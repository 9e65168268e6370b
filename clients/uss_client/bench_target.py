"""The server a `uss-bench` run measures: its URLs, its model as it describes itself, and the frames sent to it."""

from __future__ import annotations

import argparse
import datetime
import os
import sys
from dataclasses import dataclass
from typing import Any

from uss_client import protocol as P
from uss_client.bench_load import encode_sets, synthetic_frames
from uss_client.bench_report import machine
from uss_client.connection import stream_url
from uss_client.http_client import HttpSessionClient, http_base
from uss_client.jpeg import JpegEncoder


@dataclass
class Target:
    base: str  # http(s)://host:port
    ws_url: str
    metadata: dict[str, Any]  # the server's /v1/model reply
    views: int
    size: tuple[int, int]  # frame (width, height), pixels
    jpeg: JpegEncoder | None
    frames: list  # pre-encoded frame sets, one list of `views` wire frames each
    started: str  # ISO time the run began
    host: dict[str, Any]  # bench_report.machine()

    @property
    def model(self) -> dict[str, Any]:
        return {**self.metadata["model"], "input_size": self.metadata["input_size"]}


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"--size must be WxH in pixels, e.g. 640x480, got {text!r}") from None
    if not (1 <= w <= 4096 and 1 <= h <= 4096):
        raise ValueError(f"--size sides must be in 1..4096 pixels, got {text!r}")
    return w, h


def open_target(args: argparse.Namespace) -> Target:
    """Ask the server for its model, check --views against it, make the frames, and say on stderr what is
    measured on what."""
    size = parse_size(args.size)
    http_base(args.server)  # checks the URL
    base = args.server.replace("ws://", "http://").replace("wss://", "https://").split(P.WS_PATH)[0]
    metadata = HttpSessionClient(base, args.token, timeout=10).metadata()
    views = args.views or metadata["views"]
    if views != metadata["views"]:
        raise ValueError(f"--views {views}: the server's model takes {metadata['views']} views per step")
    jpeg = JpegEncoder(args.jpeg_quality, model_input=tuple(metadata["input_size"])) if args.jpeg else None
    frames = encode_sets(synthetic_frames(views, size), jpeg)  # the baseline process makes the same ones
    started = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    target = Target(base, stream_url(base), metadata, views, size, jpeg, frames, started, machine())
    host, model = target.host, target.model
    print(
        f"uss-bench: machine {host.get('cpu')}, {host.get('cores_usable', host.get('cores'))} usable cores, "
        f"load {host.get('load_average')}; model {model['file']} (config {model['config']}"
        f"{', UNTRAINED' if model.get('untrained') else ''}), {views} views at {metadata['input_size']} px; "
        f"server {base}",
        file=sys.stderr,
        flush=True,
    )
    return target


def report_head(args: argparse.Namespace, target: Target) -> dict[str, Any]:
    """What every report starts with: when, the command, the machine, the server and its model."""
    return {
        "created": target.started,
        "command": ["uss-bench", *sys.argv[1:]] if args.argv is None else ["uss-bench", *args.argv],
        "machine": target.host,
        "server": target.base,
        "model": target.model,
        "views": target.views,
    }


def load_after() -> list[float] | None:
    return list(os.getloadavg()) if hasattr(os, "getloadavg") else None
