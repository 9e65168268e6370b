"""`uss-bench`'s in-process baseline: the served model and the bench's frames through ONNX Runtime, no server.

Per step, as a session does it: decode and preprocess the frames with the server's own Rust kernels
(`uss_serve.core`: JPEG decode, resize + normalise, memory ring), run the step graph on them with the memory
bank and the prompt's tokens, push the frame tokens into the bank. So the server's FPS over this one's is
the cost of transport, sessions and scheduling alone.

`uss-bench` (in the client package, which never imports this one) runs it as a process of its own, which also
keeps its timing clear of the bench client's threads:

    python -m uss_serve.inprocess_bench --model uss.onnx --views 3 --size 640x480 --jpeg --threads 2

It talks in JSON lines. First it loads the model and prints one line that describes the baseline,
{"available": true, "model", "threads", "mode", "mode_means"}, or says why it cannot run,
{"available": false, "reason"} (and exits with status 3). Then, for every request line read from stdin,
{"prompt": "box", "seconds": 10, "warmup": 2, "min_steps": 5}, it runs one measured window and prints
{"prompt", "steps", "seconds", "latencies_ms"} (or {"error"}), until stdin ends. Between requests it waits
on stdin and costs no CPU, so the bench's own runs can interleave with its windows.

The frames are the bench's: `uss_client.bench_load.synthetic_frames` for --views and --size, JPEG-encoded at
--jpeg-quality by the same encoder with --jpeg, else raw uint8 RGB.

The prompt's tokens are seeded random values with the prompt type's token count and mask (text: pooled +
3 nouns, box 9, point 4, mask none but the anchor slot valid): the step graph's shapes are fixed, so its
cost does not depend on the values, and no tokenizer or prompt graph is needed here.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from uss_client import protocol as P
from uss_client.bench_load import Window, encode_sets, synthetic_frames
from uss_client.jpeg import JpegEncoder, JpegUnavailable

EXIT_UNAVAILABLE = 3
TEXT_TOKENS = 4  # pooled + "person", "red", "shirt" of bench_load.TEXT_PROMPT
PROMPT_TOKENS = {"text": TEXT_TOKENS, "box": None, "point": None, "mask": 0}  # None: from the config
MODE_MEANS = "uss_serve.core decode + preprocess + step graph + memory push, per step"


class BaselineUnavailable(RuntimeError):
    """Why the baseline cannot run (no model file, a different model than the server's, an unloadable file)."""


def cpu_count() -> int:
    try:
        return len(os.sched_getaffinity(0)) or 1
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def find_model(explicit: Path | None, server_model: dict[str, Any] | None) -> Path:
    """--model, else the embedded model when the server names it (or when no server record is given)."""
    from uss_serve.settings import DEFAULT_MODEL

    if explicit is not None:
        if not explicit.is_file():
            raise BaselineUnavailable(f"--model: no file at {str(explicit)!r}")
        return explicit
    name = DEFAULT_MODEL.name if server_model is None else server_model.get("file")
    if DEFAULT_MODEL.name == name and DEFAULT_MODEL.is_file():
        return DEFAULT_MODEL
    raise BaselineUnavailable(
        f"the server's /v1/model names its file ({name!r}) but not where it is; pass --model PATH to run the "
        "in-process baseline"
    )


def _names_only(value: Any) -> Any:
    """A provenance record with every string cut to its last path component: the server sends clients file
    names instead of its paths, so the file's own record compares equal only after the same cut."""
    if isinstance(value, dict):
        return {k: _names_only(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_names_only(v) for v in value]
    return re.split(r"[\\/]", value)[-1] if isinstance(value, str) else value


class Baseline:
    """The model at `model` on `threads` ONNX Runtime threads; `server_model` (the server's /v1/model "model"
    record), when given, must describe the same model."""

    def __init__(self, model: Path, threads: int, server_model: dict[str, Any] | None = None) -> None:
        try:
            import onnxruntime as ort
        except ImportError:
            raise BaselineUnavailable("onnxruntime is not installed here (pip install onnxruntime)") from None

        from uss_serve import core

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(model), sess_options=opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # ORT raises its own types
            raise BaselineUnavailable(f"ONNX Runtime cannot load {model.name!r}: {exc}") from None
        raw = self.session.get_modelmeta().custom_metadata_map.get("uss")
        if raw is None:
            raise BaselineUnavailable(f"{model.name!r} has no 'uss' metadata: not a uss-export model")
        meta = json.loads(raw)
        served = None if server_model is None else _names_only(server_model.get("provenance"))
        if served is not None and _names_only(meta.get("provenance")) != served:
            raise BaselineUnavailable(
                f"{model.name!r} is not the model the server runs (their provenance metadata differ)"
            )
        self.core = core
        self.model = model
        self.threads = threads
        self.meta = meta
        self.cfg = cfg = meta["config"]
        self.pre = meta["preprocess"]
        self.views = cfg["views"]
        side = cfg["vision"]["image_size"]
        self.size = (side, side)
        self.tokens = (side // cfg["vision"]["patch_size"]) ** 2
        self.dim = cfg["dim"]
        self.slots = cfg["memory_length"] + 1
        self.prompt_length = max(1 + cfg["max_text_nouns"], cfg["box_tokens"], cfg["point_tokens"])
        self.outputs = [o.name for o in self.session.get_outputs()]

    def _prompt_feeds(self, kind: str) -> tuple[np.ndarray, np.ndarray, bool]:
        count = PROMPT_TOKENS[kind]
        if count is None:
            count = self.cfg[f"{kind}_tokens"]
        mask = np.zeros((1, self.prompt_length), bool)
        mask[0, :count] = True
        tokens = np.random.default_rng(1).standard_normal((1, self.prompt_length, self.dim)).astype(np.float32)
        return tokens * mask[..., None], mask, kind == "mask"

    def run(
        self, kind: str, frame_sets: list[list[np.ndarray | bytes]], seconds: float, warmup: float, min_steps: int = 5
    ) -> dict[str, Any]:
        """Steps completed in a window of at least `seconds` after `warmup` (and at least `min_steps` of them),
        cycling through the frame sets (JPEG bytes or uint8 RGB arrays, as the server receives them); returns
        the prompt type, the steps, the window's length (s) and the step latencies (ms)."""
        if kind not in PROMPT_TOKENS:
            raise ValueError(f"prompt must be one of {', '.join(P.PROMPT_TYPES)}, got {kind!r}")
        tokens, prompt_mask, anchor = self._prompt_feeds(kind)
        v, s, p, c = self.views, self.slots, self.tokens, self.dim
        feeds: dict[str, np.ndarray] = {
            "prompt_tokens": tokens,
            "prompt_mask": prompt_mask,
            "intrinsics": np.zeros((1, v, 4), np.float32),
            "poses": np.tile(np.array([0, 0, 0, 1, 0, 0, 0], np.float32), (1, v, 1)),
            "geometry_valid": np.zeros(1, bool),
        }
        pre = self.pre
        antialias = pre.get("resize") == "bilinear-antialias"
        bank = self.core.MemoryBank(v, s - 1, p, c, "float32")
        if anchor:
            bank.set_anchor(np.zeros((p, c), np.float32))
        images = np.empty((v, 3, *self.size), np.float32)

        latencies: list[float] = []
        window = Window(1, seconds, min_steps)  # the same window rule as the bench's server runs
        window.open(warmup)
        i = 0
        while not window.is_closed(time.monotonic()):
            t0 = time.monotonic()
            frames = frame_sets[i % len(frame_sets)]
            if isinstance(frames[0], bytes):
                self.core.preprocess_jpeg(frames, self.size, pre["mean"], pre["std"], out=images, antialias=antialias)
            else:
                self.core.preprocess(frames, self.size, pre["mean"], pre["std"], out=images, antialias=antialias)
            feeds["images"] = images[None]
            feeds["memory"] = bank.storage(batched=True)
            feeds["memory_age"] = bank.ages(batched=True)
            feeds["memory_valid"] = bank.valid(batched=True)
            out = dict(zip(self.outputs, self.session.run(self.outputs, feeds), strict=True))
            bank.push(np.ascontiguousarray(out["frame_tokens"][0]))
            t1 = time.monotonic()
            if window.count(0, t1):
                latencies.append((t1 - t0) * 1000.0)
            i += 1
        return {"prompt": kind, "steps": len(latencies), "seconds": window.length, "latencies_ms": latencies}

    def describe(self) -> dict[str, Any]:
        return {"model": str(self.model), "threads": self.threads, "mode": "pipeline", "mode_means": MODE_MEANS}


# --- the process uss-bench runs ---------------------------------------------------------------------------------


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH in pixels, e.g. 640x480, got {text!r}") from None
    return w, h


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m uss_serve.inprocess_bench",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--model", type=Path, default=None, help="model file (default: the embedded model)")
    p.add_argument(
        "--served-model",
        type=json.loads,
        default=None,
        metavar="JSON",
        help='the server\'s /v1/model "model" record: the baseline refuses a file whose provenance differs, and '
        "without --model uses the embedded model only when this names its file",
    )
    p.add_argument("--threads", type=int, default=None, help="ONNX Runtime threads (default: the usable cores)")
    p.add_argument("--views", type=int, default=None, help="views per step (default: the model's)")
    p.add_argument("--size", type=parse_size, default=(640, 480), help="frame size WxH, pixels (default 640x480)")
    p.add_argument("--jpeg", action="store_true", help="JPEG frames, as uss-bench --jpeg (default: raw uint8 RGB)")
    p.add_argument("--jpeg-quality", type=int, default=85, help="with --jpeg (default 85)")
    return p


def _say(record: dict[str, Any]) -> None:
    sys.stdout.write(json.dumps(record) + "\n")
    sys.stdout.flush()


def _serve_requests(baseline: Baseline, frames: list) -> None:
    """One result line per request line on stdin, until stdin ends."""
    while line := sys.stdin.readline():
        if not line.strip():
            continue
        try:
            request = json.loads(line)
            result = baseline.run(
                str(request["prompt"]),
                frames,
                float(request.get("seconds", 10.0)),
                float(request.get("warmup", 2.0)),
                int(request.get("min_steps", 5)),
            )
        except (ValueError, KeyError, TypeError) as exc:
            _say({"error": f"bad request {line.strip()[:200]!r}: {type(exc).__name__}: {exc}"})
            continue
        _say(result)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        threads = args.threads or cpu_count()
        baseline = Baseline(find_model(args.model, args.served_model), threads, args.served_model)
        views = args.views or baseline.views
        if views != baseline.views:
            raise BaselineUnavailable(f"--views {views}: the model takes {baseline.views} views per step")
        jpeg = JpegEncoder(args.jpeg_quality, model_input=baseline.size) if args.jpeg else None  # as the client encodes
        frames = encode_sets(synthetic_frames(views, args.size), jpeg)
    except (BaselineUnavailable, JpegUnavailable) as exc:
        _say({"available": False, "reason": str(exc)})
        return EXIT_UNAVAILABLE
    _say({"available": True, **baseline.describe()})
    _serve_requests(baseline, frames)
    return 0


if __name__ == "__main__":
    sys.exit(main())
