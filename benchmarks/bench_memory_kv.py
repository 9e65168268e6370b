"""What caching the memory's projected keys and values could save in the step graph, at most.

    python benchmarks/bench_memory_kv.py [--memory-length 4] [--threads 1] [--rounds 300]

Two step graphs of the same weights (the tiny config, seeded random: the cost does not depend on the values),
exported as uss-export exports and run by ONNX Runtime with the server's session options, interleaved:
  projected  the step graph as served: each memory layer projects norm_kv(memory + slot code) into keys and
             values every step, for every slot and the current frame.
  cached     the bound on any K/V cache: the memory slots' keys and values of every layer arrive already
             projected (an extra input, checked to give the projected graph's outputs); only the current frame's
             are projected, and no correction is paid (an exact cache would still need one per step, since the
             keys are a LayerNorm of the stored token plus its age code, not a linear function of the token).
Prints the median milliseconds per step of each, the share of the step the cache could save, and the share of
the projected graph's kernel time in the memory's norm_kv, key and value nodes (ONNX Runtime profiling).
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch
import torch.nn.functional as F
from torch import nn
from uss_export.exporter import GRAPHS, GraphSpec, build_model, export_graph
from uss_export.layers import key_padding_bias, sinusoidal_code
from uss_export.memory import MemoryEncoder
from uss_export.model import StepGraph

from uss_serve import model_config as mc

KV_NODES = ("/cross_attn/norm_kv/", "/cross_attn/attn/k/", "/cross_attn/attn/v/")  # under .../memory/layers.i


def projected_memory_kv(encoder: MemoryEncoder, memory: torch.Tensor, memory_age: torch.Tensor) -> torch.Tensor:
    """The memory slots' keys and values as the memory layers compute them: memory [n, s, p, c], memory_age
    [n, s] -> [n, layers, 2, s * p, c]."""
    n, s, p, c = memory.shape
    time_code = sinusoidal_code(memory_age, c)  # [n, s, c]
    slot_code = torch.where(encoder.is_anchor[None, :, None], encoder.anchor_embed, time_code)
    keys = (memory + slot_code[:, :, None]).reshape(n, s * p, c)
    per_layer = []
    for layer in encoder.layers:
        normed = layer.cross_attn.norm_kv(keys)
        per_layer.append(torch.stack([layer.cross_attn.attn.k(normed), layer.cross_attn.attn.v(normed)], dim=1))
    return torch.stack(per_layer, dim=1)


class PrecomputedKVMemory(nn.Module):
    """The memory encoder with the slots' keys and values given (`kv`, set per call by `CachedStep`): only the
    current frame's keys and values are projected."""

    def __init__(self, encoder: MemoryEncoder):
        super().__init__()
        self.encoder = encoder
        self.kv: torch.Tensor | None = None  # [n, layers, 2, s * p, c]

    def forward(self, tokens, memory, memory_age, memory_valid) -> torch.Tensor:
        n, p, c = tokens.shape
        s = self.encoder.slots
        current = tokens + sinusoidal_code(torch.zeros_like(memory_age[:, :1]), c)  # [n, p, c], age 0
        valid = torch.cat([memory_valid, torch.ones_like(memory_valid[:, :1])], dim=1)  # [n, s + 1]
        bias = key_padding_bias(valid[:, :, None].expand(n, s + 1, p).reshape(n, (s + 1) * p), tokens.dtype)
        x = tokens
        for i, layer in enumerate(self.encoder.layers):
            x = layer.self_attn(x)
            block, attn = layer.cross_attn, layer.cross_attn.attn
            h, d = attn.heads, c // attn.heads
            normed = block.norm_kv(current)
            k = torch.cat([self.kv[:, i, 0], attn.k(normed)], dim=1).reshape(n, -1, h, d).transpose(1, 2)
            v = torch.cat([self.kv[:, i, 1], attn.v(normed)], dim=1).reshape(n, -1, h, d).transpose(1, 2)
            q = attn.q(block.norm_q(x)).reshape(n, p, h, d).transpose(1, 2)
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=bias).transpose(1, 2).reshape(n, p, c)
            x = layer.ffn(x + attn.proj(y))
        return x


class CachedStep(nn.Module):
    """The step graph's inputs plus `memory_kv` [b * v, layers, 2, s * p, c]; the step graph's outputs."""

    def __init__(self, model):
        super().__init__()
        self.model = model
        self.model.representation.memory = PrecomputedKVMemory(model.representation.memory)

    def forward(self, *inputs: torch.Tensor):
        *step_inputs, memory_kv = inputs
        self.model.representation.memory.kv = memory_kv
        out = self.model.step(*step_inputs)
        return out.waypoints, out.presence_logits, out.frame_tokens, out.target_logits


def session(path: Path, threads: int, profile_prefix: str | None = None) -> ort.InferenceSession:
    opts = ort.SessionOptions()  # as uss_serve.engine.Engine opens the step graph
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    if profile_prefix:
        opts.enable_profiling = True
        opts.profile_file_prefix = profile_prefix
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def export_pair(memory_length: int, folder: Path) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Write projected.onnx and cached.onnx of the same weights into `folder`; returns their feeds."""
    model, _ = build_model("tiny", seed=0, memory_length=memory_length)
    cfg = model.cfg
    spec = GRAPHS[0]
    feeds = mc.example_step_inputs(cfg, filled=cfg.memory_length)
    export_graph(StepGraph(model).eval(), spec, feeds, folder / "projected.onnx")
    with torch.no_grad():
        memory = torch.from_numpy(feeds["memory"]).reshape(-1, cfg.memory_slots, cfg.num_tokens, cfg.dim)
        age = torch.from_numpy(feeds["memory_age"]).repeat_interleave(cfg.views, dim=0)
        kv = projected_memory_kv(model.representation.memory, memory, age).numpy()
    cached_feeds = {**feeds, "memory_kv": kv}
    cached_spec = GraphSpec("", CachedStep, (*spec.inputs, "memory_kv"), spec.outputs, "")
    export_graph(CachedStep(copy.deepcopy(model)).eval(), cached_spec, cached_feeds, folder / "cached.onnx")
    return feeds, cached_feeds


def kv_kernel_share(path: Path, feeds: dict[str, np.ndarray], threads: int, runs: int, folder: Path) -> float:
    """Share of the graph's kernel time spent in the memory layers' norm_kv, key and value nodes."""
    sess = session(path, threads, str(folder / "profile"))
    for _ in range(runs):
        sess.run(None, feeds)
    events = json.loads(Path(sess.end_profiling()).read_text())
    kernels = [e for e in events if e.get("cat") == "Node" and e["name"].endswith("_kernel_time")]
    kernels = kernels[len(kernels) // runs * 5 :]  # the first 5 runs warm up
    kv = sum(e["dur"] for e in kernels if "/memory/" in e["name"] and any(k in e["name"] for k in KV_NODES))
    return kv / max(sum(e["dur"] for e in kernels), 1)


def time_interleaved(runs: dict[str, tuple[ort.InferenceSession, dict]], rounds: int) -> dict[str, float]:
    """Median milliseconds per run of each (session, feeds), the runs interleaved so that drift of a shared
    machine hits them alike; the first 5 rounds warm up."""
    times: dict[str, list[float]] = {name: [] for name in runs}
    for _ in range(rounds + 5):
        for name, (sess, feeds) in runs.items():
            t0 = time.perf_counter()
            sess.run(None, feeds)
            times[name].append(time.perf_counter() - t0)
    return {name: statistics.median(t[5:]) * 1e3 for name, t in times.items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--memory-length", type=int, default=mc.get_config("tiny").memory_length)
    p.add_argument("--threads", type=int, default=1, help="ONNX Runtime intra-op threads")
    p.add_argument("--rounds", type=int, default=300, help="timed steps per graph, interleaved")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        feeds, cached_feeds = export_pair(args.memory_length, folder)
        runs = {
            "projected": (session(folder / "projected.onnx", args.threads), feeds),
            "cached": (session(folder / "cached.onnx", args.threads), cached_feeds),
        }
        # The cached graph reads no `memory` (its keys and values arrive in memory_kv), so the export drops it.
        runs = {name: (sess, {i.name: f[i.name] for i in sess.get_inputs()}) for name, (sess, f) in runs.items()}
        want, got = (sess.run(None, f) for sess, f in runs.values())
        worst = max(float(np.abs(w - g).max()) for w, g in zip(want, got, strict=True))
        if worst > 1e-3:
            raise SystemExit(f"bench_memory_kv: the cached graph deviates from the projected one by {worst:.3g}")
        med = time_interleaved(runs, args.rounds)
        share = kv_kernel_share(folder / "projected.onnx", feeds, args.threads, 40, folder)
    print(f"memory_length {args.memory_length}, {args.threads} threads, outputs agree within {worst:.1e}")
    for name, value in med.items():
        print(f"{name:9s} step: median {value:.2f} ms over {args.rounds} steps")
    print(f"cached K/V saves at most {100 * (1 - med['cached'] / med['projected']):.1f}% of the step")
    print(f"memory norm_kv + K + V nodes (current frame included): {100 * share:.1f}% of the kernel time")


if __name__ == "__main__":
    main()
