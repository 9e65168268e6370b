"""The in-process baseline of `uss-bench`: the same model and frames through ONNX Runtime, with no server.

Per step, as a session does it: decode and preprocess the frames, run the step graph on them with the
memory bank and the prompt's tokens, push the frame tokens into the bank. With `uss_serve` importable this
uses the server's own Rust kernels (`uss_serve.core`: JPEG decode, resize + normalise, memory ring), so the
server's FPS over the baseline's is the cost of transport, sessions and scheduling alone ("pipeline" mode).
Without it, frames are preprocessed once before timing and the memory is held fixed ("graph" mode: the
step graph alone), which the report says.

The prompt's tokens are seeded random values with the prompt type's token count and mask (text: pooled +
3 nouns, box 9, point 4, mask none but the anchor slot valid): the step graph's shapes are fixed, so its
cost does not depend on the values, and no tokenizer or prompt graph is needed here.

Imports onnxruntime (and uss_serve) lazily: `uss-bench` runs without them and reports why there is no
baseline.
"""

from __future__ import annotations

import json
import os
import re
import time
from pathlib import Path
from typing import Any

import numpy as np

from uss_client.bench_load import Window

TEXT_TOKENS = 4  # pooled + "person", "red", "shirt" of bench_load.TEXT_PROMPT
PROMPT_TOKENS = {"text": TEXT_TOKENS, "box": None, "point": None, "mask": 0}  # None: from the config


class BaselineUnavailable(RuntimeError):
    """Why the baseline cannot run (no onnxruntime, no model file, a different model than the server's)."""


def cpu_count() -> int:
    try:
        return len(os.sched_getaffinity(0)) or 1
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def find_model(explicit: Path | None, server_model: dict[str, Any]) -> Path:
    """--model, else the server's embedded model when uss_serve is installed here and has that file."""
    if explicit is not None:
        if not explicit.is_file():
            raise BaselineUnavailable(f"--model: no file at {str(explicit)!r}")
        return explicit
    name = server_model.get("file")
    try:
        from uss_serve.settings import DEFAULT_MODEL
    except ImportError:
        DEFAULT_MODEL = None  # noqa: N806
    if DEFAULT_MODEL is not None and DEFAULT_MODEL.name == name and DEFAULT_MODEL.is_file():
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
    def __init__(self, model: Path, threads: int, server_model: dict[str, Any] | None = None) -> None:
        try:
            import onnxruntime as ort
        except ImportError:
            raise BaselineUnavailable("onnxruntime is not installed here (pip install onnxruntime)") from None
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
        try:
            from uss_serve import core
        except ImportError:
            core = None
        self.core = core
        self.mode = "pipeline" if core is not None else "graph"

    # --- inputs ---------------------------------------------------------------------------------------------
    def _prompt_feeds(self, kind: str) -> tuple[np.ndarray, np.ndarray, bool]:
        count = PROMPT_TOKENS[kind]
        if count is None:
            count = self.cfg[f"{kind}_tokens"]
        mask = np.zeros((1, self.prompt_length), bool)
        mask[0, :count] = True
        tokens = np.random.default_rng(1).standard_normal((1, self.prompt_length, self.dim)).astype(np.float32)
        return tokens * mask[..., None], mask, kind == "mask"

    def _images_numpy(self, frames: list[np.ndarray]) -> np.ndarray:
        """Nearest-neighbour squash resize + normalise, for graph mode (done before timing)."""
        h, w = self.size
        out = np.empty((1, self.views, 3, h, w), np.float32)
        mean = np.asarray(self.pre["mean"], np.float32)[:, None, None]
        std = np.asarray(self.pre["std"], np.float32)[:, None, None]
        for v, frame in enumerate(frames):
            rows = (np.arange(h) * frame.shape[0] // h).clip(0, frame.shape[0] - 1)
            cols = (np.arange(w) * frame.shape[1] // w).clip(0, frame.shape[1] - 1)
            small = frame[rows][:, cols].transpose(2, 0, 1).astype(np.float32) / 255.0
            out[0, v] = (small - mean) / std
        return out

    # --- the run --------------------------------------------------------------------------------------------
    def run(
        self,
        kind: str,
        frame_sets: list[list[np.ndarray | bytes]],
        seconds: float,
        warmup: float,
        decoded: list[list[np.ndarray]],
        min_steps: int = 5,
    ) -> dict[str, Any]:
        """Steps completed in a window of at least `seconds` after `warmup` (and at least `min_steps` of them),
        cycling through the frame sets; returns steps, the window's length and the step latencies.

        frame_sets: as the server receives them (JPEG bytes or raw arrays); decoded: the same as uint8 RGB,
        used in graph mode."""
        tokens, prompt_mask, anchor = self._prompt_feeds(kind)
        v, s, p, c = self.views, self.slots, self.tokens, self.dim
        feeds: dict[str, np.ndarray] = {
            "prompt_tokens": tokens,
            "prompt_mask": prompt_mask,
            "intrinsics": np.zeros((1, v, 4), np.float32),
            "poses": np.tile(np.array([0, 0, 0, 1, 0, 0, 0], np.float32), (1, v, 1)),
            "geometry_valid": np.zeros(1, bool),
        }
        if self.cfg.get("command_input"):  # the previous velocity command; its value does not change the cost
            feeds["last_command"] = np.zeros((1, 3), np.float32)
        pre = self.pre
        antialias = pre.get("resize") == "bilinear-antialias"
        if self.core is not None:
            bank = self.core.MemoryBank(v, s - 1, p, c, "float32")
            if anchor:
                bank.set_anchor(np.zeros((p, c), np.float32))
            images = np.empty((v, 3, *self.size), np.float32)
        else:
            bank = None
            prepared = [self._images_numpy(d) for d in decoded]
            rng = np.random.default_rng(2)
            feeds["memory"] = rng.standard_normal((1, v, s, p, c)).astype(np.float32)
            feeds["memory_age"] = np.arange(1, s + 1, dtype=np.float32)[None]
            valid = np.ones((1, s), bool)
            valid[0, -1] = anchor
            feeds["memory_valid"] = valid

        latencies: list[float] = []
        window = Window(1, seconds, min_steps)  # the same window rule as the server runs
        window.open(warmup)
        i = 0
        while not window.is_closed(time.monotonic()):
            t0 = time.monotonic()
            frames = frame_sets[i % len(frame_sets)]
            if bank is not None:
                if isinstance(frames[0], bytes):
                    self.core.preprocess_jpeg(
                        frames, self.size, pre["mean"], pre["std"], out=images, antialias=antialias
                    )
                else:
                    self.core.preprocess(frames, self.size, pre["mean"], pre["std"], out=images, antialias=antialias)
                feeds["images"] = images[None]
                feeds["memory"] = bank.storage(batched=True)
                feeds["memory_age"] = bank.ages(batched=True)
                feeds["memory_valid"] = bank.valid(batched=True)
            else:
                feeds["images"] = prepared[i % len(prepared)]
            out = dict(zip(self.outputs, self.session.run(self.outputs, feeds), strict=True))
            if bank is not None:
                bank.push(np.ascontiguousarray(out["frame_tokens"][0]))
            t1 = time.monotonic()
            if window.count(0, t1):
                latencies.append((t1 - t0) * 1000.0)
            i += 1
        return {"steps": len(latencies), "seconds": window.length, "latencies_ms": latencies}

    def describe(self) -> dict[str, Any]:
        return {
            "model": str(self.model),
            "threads": self.threads,
            "mode": self.mode,
            "mode_means": "uss_serve.core decode + preprocess + step graph + memory push, per step"
            if self.mode == "pipeline"
            else "step graph alone (frames preprocessed before timing, memory held fixed)",
        }
