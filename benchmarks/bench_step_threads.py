"""Does a step gain from the server's spare core? The worker's step (fused JPEG decode + resize, step graph,
memory push) as the server runs it, under four settings, interleaved in rounds:

    python benchmarks/bench_step_threads.py [--model uss_serve/models/uss-tiny.onnx] [--rounds 3] [--steps 150]

  rust threads 1 or 2   the views of a frame decoded one after another on the worker thread (the server's
                        setting) or spread over two threads (`uss_serve.core.set_num_threads(2)`)
  ORT spinning on/off   ONNX Runtime's intra-op threads (2) spin-wait after a run (its default, the server's
                        setting) or sleep at once (`session.intra_op.allow_spinning` 0), leaving the core free
                        for the next decode

The frames are `uss-bench --jpeg`'s: 3 views of 640x480, `uss_client.bench_load.synthetic_frames`, JPEG q90.
Prints the median decode and graph milliseconds and the mean step per setting and round.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort
from uss_client.bench_load import encode_sets, synthetic_frames
from uss_client.jpeg import JpegEncoder

from uss_serve import core
from uss_serve.settings import DEFAULT_MODEL


def session(model: Path, spinning: bool) -> ort.InferenceSession:
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 2
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    return ort.InferenceSession(str(model), sess_options=opts, providers=["CPUExecutionProvider"])


class Steps:
    """The worker's step on one model: a box prompt's token count, an empty memory filling as it goes."""

    def __init__(self, model: Path) -> None:
        self.model = model
        meta = json.loads(session(model, True).get_modelmeta().custom_metadata_map["uss"])
        cfg, self.pre = meta["config"], meta["preprocess"]
        self.views, side = cfg["views"], cfg["vision"]["image_size"]
        self.size = (side, side)
        self.tokens, self.dim = (side // cfg["vision"]["patch_size"]) ** 2, cfg["dim"]
        self.memory = cfg["memory_length"]
        length = max(1 + cfg["max_text_nouns"], cfg["box_tokens"], cfg["point_tokens"])
        mask = np.zeros((1, length), bool)
        mask[0, : cfg["box_tokens"]] = True
        v = self.views
        self.feeds = {
            "prompt_tokens": np.zeros((1, length, self.dim), np.float32),
            "prompt_mask": mask,
            "intrinsics": np.zeros((1, v, 4), np.float32),
            "poses": np.tile(np.array([0, 0, 0, 1, 0, 0, 0], np.float32), (1, v, 1)),
            "geometry_valid": np.zeros(1, bool),
        }
        self.frame_sets = encode_sets(synthetic_frames(v, (480, 640), 8), JpegEncoder(model_input=self.size))

    def run(self, spinning: bool, rust_threads: int, steps: int, warmup: int = 20) -> tuple[float, float, float]:
        """(median decode ms, median graph ms, mean step ms) over `steps` steps after `warmup`."""
        sess = session(self.model, spinning)
        core.set_num_threads(rust_threads)
        outputs = [o.name for o in sess.get_outputs()]
        bank = core.MemoryBank(self.views, self.memory, self.tokens, self.dim, "float32")
        images = np.empty((self.views, 3, *self.size), np.float32)
        decode, graph = [], []
        for i in range(warmup + steps):
            t0 = time.perf_counter()
            frames = self.frame_sets[i % len(self.frame_sets)]
            core.preprocess_jpeg(frames, self.size, self.pre["mean"], self.pre["std"], out=images, antialias=True)
            t1 = time.perf_counter()
            feeds = {
                **self.feeds,
                "images": images[None],
                "memory": bank.storage(batched=True),
                "memory_age": bank.ages(batched=True),
                "memory_valid": bank.valid(batched=True),
            }
            out = dict(zip(outputs, sess.run(outputs, feeds), strict=True))
            bank.push(np.ascontiguousarray(out["frame_tokens"][0]))
            if i >= warmup:
                decode.append(t1 - t0)
                graph.append(time.perf_counter() - t1)
        core.set_num_threads(1)
        ms = 1000.0
        return float(np.median(decode)) * ms, float(np.median(graph)) * ms, (sum(decode) + sum(graph)) / steps * ms


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", type=Path, default=DEFAULT_MODEL, help="the served model (default: the embedded one)")
    p.add_argument("--rounds", type=int, default=3, help="rounds of the four settings, interleaved")
    p.add_argument("--steps", type=int, default=150, help="measured steps per setting and round")
    args = p.parse_args()
    steps = Steps(args.model)
    print(f"{args.model.name}: 3 views 640x480 JPEG, {[len(b) for b in steps.frame_sets[0]]} bytes")
    for r in range(args.rounds):
        for spinning in (True, False):
            for threads in (1, 2):
                decode, graph, step = steps.run(spinning, threads, args.steps)
                print(
                    f"round {r}  ORT spinning {'on ' if spinning else 'off'}  rust threads {threads}:  "
                    f"decode {decode:5.2f} ms  graph {graph:5.2f} ms  step {step:5.2f} ms ({1000 / step:4.1f}/s)"
                )


if __name__ == "__main__":
    main()
