"""Helpers for the server tests: a real USS export, a real `uss-serve` process on loopback, and an independent
in-process reference (ONNX Runtime + the Rust core called directly) that the server's outputs must equal.

The reference follows docs/PROTOCOL.md's description of a session, written separately from uss_serve's own
stepping code so that the two check each other: prompt encoded once on the start frames, memory pushed after
each step (a mask anchor dated to the prompted frame), presence = sigmoid(logit), the paper's fallback, and
velocity = waypoints_to_velocity over config.waypoint_dt with the server's default limits.
"""

from __future__ import annotations

import functools
import json
import math
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import onnxruntime as ort
import simplejpeg
from PIL import Image
from uss_client import codec
from uss_client import protocol as P

from uss_serve import core
from uss_serve.model_config import USSConfig, default_intrinsics, default_poses
from uss_serve.settings import DEFAULT_MODEL
from uss_serve.tokenizer import ClipTokenizer
from uss_serve.velocity import VelocityLimits

READY_LINE = re.compile(r"^uss-serve ready: .* listening on https?://([^ ]+):(\d+) ")
START_TIMEOUT_S = 120.0


# --- the model ----------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=1)
def model_file() -> Path:
    """$USS_TEST_MODEL, else the embedded default, else a seeded tiny model exported once per test run."""
    if os.environ.get("USS_TEST_MODEL"):
        return Path(os.environ["USS_TEST_MODEL"])
    if DEFAULT_MODEL.is_file():
        return DEFAULT_MODEL
    out = Path(tempfile.mkdtemp(prefix="uss-test-model-")) / "uss-tiny.onnx"
    exe = shutil.which("uss-export")
    cmd = [exe] if exe else [sys.executable, "-m", "uss_export.exporter"]
    done = subprocess.run(
        [*cmd, "--config", "tiny", "--seed", "0", "--out", str(out)], capture_output=True, text=True, timeout=600
    )
    if done.returncode != 0:
        raise RuntimeError(f"uss-export failed (install ./export, or set USS_TEST_MODEL):\n{done.stderr[-2000:]}")
    return out


def free_port() -> int:
    """A port free on loopback now, for a process under test that must be told its port (scripts)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def model_metadata(path: Path) -> dict:
    """The "uss" metadata record of an exported model (config, provenance, ...)."""
    import onnx

    meta = {p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props}
    return json.loads(meta["uss"])


def model_config(path: Path) -> USSConfig:
    return USSConfig.from_dict(model_metadata(path)["config"])


# --- a uss-serve process ---------------------------------------------------------------------------------


class ServerProcess:
    """`uss-serve` on 127.0.0.1 and a free port; started, waited for until ready, stopped."""

    def __init__(self, *args: str, model: Path | None = None, threads: int = 1, env: dict | None = None) -> None:
        exe = shutil.which("uss-serve")
        cmd = [exe] if exe else [sys.executable, "-m", "uss_serve.cli"]
        self.cmd = [*cmd, "--model", str(model or model_file()), "--port", "0", "--threads", str(threads), *args]
        self.lines: list[str] = []
        self.proc: subprocess.Popen | None = None
        self.extra_env = env or {}
        self.host = "127.0.0.1"
        self.port = 0

    def __enter__(self) -> ServerProcess:
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        env.pop("USS_SERVE_TOKEN", None)
        env.update(self.extra_env)
        self.proc = subprocess.Popen(self.cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        ready = threading.Event()

        def pump() -> None:
            for line in self.proc.stdout:
                self.lines.append(line.rstrip("\n"))
                match = READY_LINE.match(line)
                if match:
                    self.host, self.port = match.group(1), int(match.group(2))
                    ready.set()

        self._pump = threading.Thread(target=pump, daemon=True)
        self._pump.start()
        deadline = time.monotonic() + START_TIMEOUT_S
        while not ready.wait(0.1):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError("uss-serve did not become ready:\n" + "\n".join(self.lines[-30:]))
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
        if any("ERROR" in line or "Traceback" in line for line in self.lines):
            print("uss-serve output:\n" + "\n".join(self.lines[-200:]))  # shown by pytest with a failure

    def wait(self, timeout: float) -> int:
        """Wait for the process to exit by itself; returns its exit code once every line it printed is in `lines`."""
        code = self.proc.wait(timeout=timeout)
        self._pump.join(timeout)
        return code

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    @property
    def http(self) -> str:
        return f"http://{self.host}:{self.port}"

    @property
    def ws(self) -> str:
        return f"ws://{self.host}:{self.port}{P.WS_PATH}"

    @property
    def ready_line(self) -> str:
        return next(line for line in self.lines if READY_LINE.match(line))


# --- frames and prompts --------------------------------------------------------------------------------------


def make_frames(views: int, seed: int, hw: tuple[int, int] = (120, 160), jpeg_views: Sequence[int] = ()) -> list:
    """Smooth random RGB frames (so JPEG keeps them close); views listed in jpeg_views are sent as JPEG bytes."""
    rng = np.random.default_rng(seed)
    h, w = hw
    out: list = []
    for v in range(views):
        coarse = rng.integers(0, 256, (h // 8 + 1, w // 8 + 1, 3), dtype=np.uint8)
        frame = np.asarray(Image.fromarray(coarse).resize((w, h), Image.BILINEAR))
        out.append(simplejpeg.encode_jpeg(np.ascontiguousarray(frame), quality=90) if v in jpeg_views else frame)
    return out


def box_mask(hw: tuple[int, int], box: tuple[int, int, int, int]) -> np.ndarray:
    mask = np.zeros(hw, np.uint8)
    x1, y1, x2, y2 = box
    mask[y1:y2, x1:x2] = 1
    return mask


# --- the reference -----------------------------------------------------------------------------------------


class Reference:
    """One session computed in-process, step by step, for comparison with the server."""

    def __init__(self, model: Path | None = None, limits: VelocityLimits | None = None) -> None:
        path = Path(model or model_file())
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1  # the server under test runs --threads 1: same kernels, same sums
        opts.inter_op_num_threads = 1
        self.step_g = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        meta = json.loads(self.step_g.get_modelmeta().custom_metadata_map["uss"])
        self.cfg = cfg = USSConfig.from_dict(meta["config"])
        self.text_g = ort.InferenceSession(
            str(path.parent / meta["graphs"]["text"]), opts, providers=["CPUExecutionProvider"]
        )
        self.prompt_g = ort.InferenceSession(
            str(path.parent / meta["graphs"]["prompt"]), opts, providers=["CPUExecutionProvider"]
        )
        self.pre = meta["preprocess"]
        self.limits = limits or VelocityLimits()
        self.tokenizer = ClipTokenizer(context_length=cfg.text.context_length)
        v, l, c = cfg.views, cfg.prompt_length, cfg.dim
        self.bank = core.MemoryBank(v, cfg.memory_length, cfg.num_tokens, c)
        self.tokens, self.mask, self.anchor = np.zeros((l, c), np.float32), np.zeros(l, bool), None
        self.intrinsics = np.tile(default_intrinsics(cfg), (v, 1))
        self.poses, self.geometry = default_poses(v), False
        self.plan = self.command = self.timestamp = None

    def _images(self, frames: list) -> tuple[np.ndarray, list[tuple[int, int]]]:
        decoded = [core.decode_jpeg(f) if isinstance(f, bytes) else f for f in frames]
        images = core.preprocess(
            decoded,
            tuple(self.pre["size"]),
            tuple(self.pre["mean"]),
            tuple(self.pre["std"]),
            antialias=self.pre["resize"] == "bilinear-antialias",
        )
        return images[None], [f.shape[:2] for f in decoded]  # [1, v, 3, h, w]

    def _run_step(self, images: np.ndarray, tokens, mask, valid=None) -> dict[str, np.ndarray]:
        ages = np.array(self.bank.ages())[None]  # the anchor slot's age is not read by the graph
        feeds = {
            "images": images,
            "prompt_tokens": tokens[None],
            "prompt_mask": mask[None],
            "memory": np.array(self.bank.storage())[None],
            "memory_age": ages,
            "memory_valid": np.array(self.bank.valid())[None] if valid is None else valid,
            "intrinsics": self.intrinsics[None],
            "poses": self.poses[None],
            "geometry_valid": np.array([self.geometry]),
        }
        names = [o.name for o in self.step_g.get_outputs()]
        return dict(zip(names, self.step_g.run(names, feeds), strict=True))

    def open(self, prompt: dict, frames: list, timestamp: float, intrinsics=None, poses=None) -> dict:
        cfg = self.cfg
        images, sizes = self._images(frames)
        l, c, hw = cfg.prompt_length, cfg.dim, cfg.image_size
        self.bank.reset()
        self.anchor = None
        kind = prompt["type"]
        if kind == "text":
            tp = self.tokenizer.prompt(prompt["text"], cfg.max_text_nouns)
            out = self.text_g.run(
                None,
                {"token_ids": tp.token_ids[None], "noun_index": tp.noun_index[None], "noun_mask": tp.noun_mask[None]},
            )
            names = [o.name for o in self.text_g.get_outputs()]
            out = dict(zip(names, out, strict=True))
            self.tokens, self.mask = out["prompt_tokens"][0], out["prompt_mask"][0]
        else:
            view = prompt.get("view", 0)
            fh, fw = sizes[view]
            unprompted = self._run_step(
                images, np.zeros((l, c), np.float32), np.zeros(l, bool), valid=np.zeros((1, cfg.memory_slots), bool)
            )
            ftok = unprompted["frame_tokens"][0, view]  # [p, c]
            feeds = {
                "box_roi": np.zeros((1, c, cfg.box_roi, cfg.box_roi), np.float32),
                "point_roi": np.zeros((1, c, cfg.point_roi, cfg.point_roi), np.float32),
                "mask": np.zeros((1, 1, hw, hw), np.float32),
                "frame_tokens": ftok[None],
            }
            sx, sy = hw / fw, hw / fh
            if kind == "mask":
                levels = np.where(np.asarray(prompt["mask"]) != 0, 255, 0).astype(np.uint8)
                small = np.asarray(Image.fromarray(levels).resize((hw, hw), Image.BILINEAR)) >= 128
                feeds["mask"] = small.astype(np.float32)[None, None]
            else:
                if kind == "box":
                    x1, y1, x2, y2 = prompt["box"]
                    box = [x1 * sx, y1 * sy, x2 * sx, y2 * sy]
                    side = cfg.box_roi
                else:
                    x, y = prompt["point"]
                    half = cfg.point_box_px / 2
                    box = [x * sx - half, y * sy - half, x * sx + half, y * sy + half]
                    side = cfg.point_roi
                feeds[f"{kind}_roi"] = core.roi_align(
                    ftok,
                    (cfg.grid, cfg.grid),
                    np.array([box], np.float32),
                    (side, side),
                    spatial_scale=1 / cfg.vision.patch_size,
                    sampling_ratio=cfg.roi_sampling_ratio,
                    aligned=cfg.roi_aligned,
                )
            names = [o.name for o in self.prompt_g.get_outputs()]
            out = dict(zip(names, self.prompt_g.run(names, feeds), strict=True))
            self.tokens, self.mask = np.zeros((l, c), np.float32), np.zeros(l, bool)
            if kind == "mask":
                self.anchor = out["mask_anchor"][0]
                self.bank.set_anchor(self.anchor)
            else:
                got = out[f"{kind}_tokens"][0]
                self.tokens[: len(got)], self.mask[: len(got)] = got, True
        if intrinsics is not None:
            scale = np.array([[hw / w, hw / h, hw / w, hw / h] for h, w in sizes], np.float32)
            self.intrinsics, self.poses, self.geometry = np.asarray(intrinsics, np.float32) * scale, poses, True
        self.plan = self.command = self.timestamp = None
        return self._step(images, timestamp)

    def step(self, frames: list, timestamp: float) -> dict:
        return self._step(self._images(frames)[0], timestamp)

    def reset(self) -> None:
        self.bank.reset()
        if self.anchor is not None:
            self.bank.set_anchor(self.anchor)
        self.plan = self.command = self.timestamp = None

    def _step(self, images: np.ndarray, timestamp: float) -> dict:
        out = self._run_step(images, self.tokens, self.mask)
        waypoints = out["waypoints"][0]
        presence = 1 / (1 + np.exp(-out["presence_logits"][0].astype(np.float64)))
        self.bank.push(out["frame_tokens"][0])
        dt = None if self.timestamp is None else timestamp - self.timestamp
        fallback = bool(np.all(presence < 0.5))
        plan = waypoints.astype(np.float64)
        if fallback:
            plan = np.zeros((0, 2)) if self.plan is None else self._dead_reckon(self.plan, self.command, dt)[1:]
        if len(plan):
            lim = self.limits
            command = np.array(
                core.waypoints_to_velocity(
                    plan,
                    self.cfg.waypoint_dt,
                    max_forward=lim.max_forward,
                    max_backward=lim.max_backward,
                    max_lateral=lim.max_lateral,
                    max_yaw_rate=lim.max_yaw_rate,
                    previous=None if self.command is None else tuple(self.command),
                    dt=dt,
                )
            )
        else:
            command = np.zeros(3)
        self.plan, self.command, self.timestamp = plan, command, timestamp
        return {
            "waypoints": waypoints,
            "presence": presence.astype(np.float32),
            "velocity": command,
            "plan": plan,
            "fallback": fallback,
        }

    @staticmethod
    def _dead_reckon(plan: np.ndarray, command, dt) -> np.ndarray:
        if command is None or dt is None:
            return plan
        vx, vy, wz = command
        th = wz * dt
        if abs(wz) < 1e-9:
            d = np.array([vx * dt, vy * dt])
        else:
            d = (
                np.array([vx * math.sin(th) - vy * (1 - math.cos(th)), vx * (1 - math.cos(th)) + vy * math.sin(th)])
                / wz
            )
        rot = np.array([[math.cos(th), math.sin(th)], [-math.sin(th), math.cos(th)]])  # R(-th)
        return (plan - d) @ rot.T


def assert_result_matches(got: dict, want: dict) -> None:
    """A server result equals the reference's: same graph, same inputs, same thread count."""
    assert got["type"] == P.RESULT, got
    np.testing.assert_allclose(got["waypoints"], want["waypoints"], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(got["presence"], want["presence"], rtol=1e-5, atol=1e-6)
    assert got["fallback"] == want["fallback"]
    np.testing.assert_allclose(got["plan"], want["plan"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(got["velocity"], want["velocity"], rtol=1e-5, atol=1e-5)
    assert set(got["server_timing"]) >= set(P.TIMING_FIELDS)


# --- metrics ---------------------------------------------------------------------------------------------------


def metric_sample(text: str, name: str, labels: str = "") -> float:
    """The value of one sample in Prometheus text (labels: the exact inside of {...}, or a prefix of it)."""
    for line in text.splitlines():
        if line.startswith("#"):
            continue
        head, _, value = line.rpartition(" ")
        if head == name or (head.startswith(name + "{") and labels in head):
            if not labels or labels in head:
                return float(value)
    raise AssertionError(f"no sample {name}{{{labels}}} in the metrics")


# --- clients -------------------------------------------------------------------------------------------------


class WsClient:
    """A blocking WebSocket client speaking the protocol's msgpack (websockets' sync API)."""

    def __init__(
        self, server: ServerProcess, token: str | None = None, read_metadata: bool = True, protocol: int | None = None
    ) -> None:
        from websockets.sync.client import connect

        headers = {"Authorization": f"Bearer {token}"} if token else {}
        if protocol is not None:
            headers[P.PROTOCOL_HEADER] = str(protocol)
        self.conn = connect(server.ws, additional_headers=headers, max_size=None, open_timeout=30).__enter__()
        self.metadata = self.recv() if read_metadata else None

    def send(self, msg: dict) -> None:
        self.conn.send(codec.packb(msg))

    def send_raw(self, data: bytes | str) -> None:
        self.conn.send(data)

    def recv(self, timeout: float = 60.0) -> dict:
        return codec.unpackb(self.conn.recv(timeout=timeout))

    def request(self, msg: dict, timeout: float = 60.0) -> dict:
        self.send(msg)
        return self.recv(timeout)

    def close(self) -> None:
        self.conn.close()

    def __enter__(self) -> WsClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def http_post(client, path: str, msg: dict | None = None, secret: str | None = None, **kw):
    """POST a msgpack body; returns (status, decoded reply)."""
    headers = {"content-type": P.MSGPACK, "accept": P.MSGPACK, **kw.pop("headers", {})}
    if secret is not None:
        headers[P.SECRET_HEADER] = secret
    body = b"" if msg is None else codec.packb(msg)
    r = client.post(path, content=body, headers=headers, **kw)
    return r.status_code, codec.unpackb(r.content)
