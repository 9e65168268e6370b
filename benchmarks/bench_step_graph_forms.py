"""Does the step graph run faster in another form? The exported graph (symbolic batch `b`, float32) against the
same graph fixed to batch 1 at load and against its MatMuls quantised to int8, interleaved in rounds:

    python benchmarks/bench_step_graph_forms.py [--model uss_serve/models/uss-tiny.onnx] [--rounds 8] [--runs 10]

  exported       what the server loads: ONNX Runtime, all optimisations, 2 intra-op threads
  batch 1        the same with `b` fixed to 1 (`add_free_dimension_override_by_name`), so that the optimiser folds
                 the shape arithmetic a symbolic batch keeps
  int8 MatMul    `onnxruntime.quantization.quantize_dynamic` (int8 weights) of the graph after the basic
                 optimisations, which fold the weights' Transposes so that the quantiser sees them as constants

Every form runs the same random inputs (a batch of 1, every memory slot and prompt token valid). Prints each
form's node count after optimisation, its best mean run over `--rounds` rounds of `--runs` runs, the ratio to the
exported graph, and how far its outputs are from the exported graph's.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnxruntime.quantization import QuantType, quantize_dynamic

from uss_serve.settings import DEFAULT_MODEL


def options(level=ort.GraphOptimizationLevel.ORT_ENABLE_ALL, saved: Path | None = None) -> ort.SessionOptions:
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 2
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = level
    opts.log_severity_level = 3
    if saved is not None:
        opts.optimized_model_filepath = str(saved)
    return opts


def session(model: Path, opts: ort.SessionOptions) -> ort.InferenceSession:
    return ort.InferenceSession(str(model), sess_options=opts, providers=["CPUExecutionProvider"])


def forms(model: Path, scratch: Path) -> dict[str, tuple[ort.InferenceSession, int]]:
    """Each form's session and its node count after ONNX Runtime's optimisations."""
    basic, quantised = scratch / "basic.onnx", scratch / "int8.onnx"
    session(model, options(ort.GraphOptimizationLevel.ORT_ENABLE_BASIC, basic))
    quantize_dynamic(str(basic), str(quantised), weight_type=QuantType.QInt8, op_types_to_quantize=["MatMul", "Gemm"])
    optimised = {
        name: scratch / f"{name.replace(' ', '_')}.opt.onnx" for name in ("exported", "batch 1", "int8 MatMul")
    }
    fixed = options(saved=optimised["batch 1"])
    fixed.add_free_dimension_override_by_name("b", 1)
    built = {
        "exported": session(model, options(saved=optimised["exported"])),
        "batch 1": session(model, fixed),
        "int8 MatMul": session(quantised, options(saved=optimised["int8 MatMul"])),
    }
    return {name: (s, len(onnx.load(optimised[name]).graph.node)) for name, s in built.items()}


def random_feeds(sess: ort.InferenceSession) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    feeds = {}
    for i in sess.get_inputs():
        shape = [d if isinstance(d, int) else 1 for d in i.shape]
        feeds[i.name] = np.ones(shape, bool) if i.type == "tensor(bool)" else rng.standard_normal(shape, np.float32)
    return feeds


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", type=Path, default=DEFAULT_MODEL, help="the served model (default: the embedded one)")
    p.add_argument("--rounds", type=int, default=8, help="rounds of the three forms, interleaved")
    p.add_argument("--runs", type=int, default=10, help="runs per form and round")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as scratch:
        built = forms(args.model, Path(scratch))
    feeds = random_feeds(built["exported"][0])
    reference = built["exported"][0].run(None, feeds)
    names = [o.name for o in built["exported"][0].get_outputs()]
    best = dict.fromkeys(built, float("inf"))
    for r in range(args.rounds):
        order = list(built) if r % 2 == 0 else list(built)[::-1]
        for name in order:
            sess = built[name][0]
            start = time.perf_counter()
            for _ in range(args.runs):
                sess.run(None, feeds)
            best[name] = min(best[name], (time.perf_counter() - start) / args.runs * 1000.0)
    print(f"{args.model.name}: best mean run of {args.rounds} rounds x {args.runs} runs, 2 intra-op threads")
    for name, (sess, nodes) in built.items():
        outputs = sess.run(None, feeds)
        far = ", ".join(
            f"{n} {float(np.abs(o - ref).max()):.2g}" for n, o, ref in zip(names, outputs, reference, strict=True)
        )
        ratio = best["exported"] / best[name]
        print(f"  {name:12s} {nodes:5d} nodes  {best[name]:6.2f} ms  {ratio:4.2f}x the exported  (max |diff| {far})")


if __name__ == "__main__":
    main()
