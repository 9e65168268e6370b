"""`uss-export`: turn a USS model into the three ONNX graphs uss-serve runs.

    NAME.onnx         step graph: frames + prompt tokens + memory -> waypoints, presence, frame tokens
    NAME.text.onnx    text tower + text prompt MLP (run once per text prompt)
    NAME.prompt.onnx  box / point / mask prompt heads (run once per spatial prompt)

The world model and its EMA target pathway are training-only and appear in none of them. RoIAlign, image
preprocessing, the memory ring buffer and the waypoint-to-velocity rule stay outside the graphs (Rust
hot path), so a steady-state control step is one ONNX Runtime call. Everything the server needs to serve
the files (config, preprocessing, tokenizer identity, provenance) is written as JSON into the metadata
property "uss" of NAME.onnx; `--model NAME.onnx` is all a user passes.
"""

from __future__ import annotations

import argparse
import copy
import datetime as _dt
import json
import os
import subprocess
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
import torch
from torch import nn

from uss_serve import model_config as mc
from uss_serve.tokenizer import vocab_sha256

from .checkpoints import load_training_checkpoint
from .model import USS, PromptGraph, StepGraph, TextGraph

FORMAT_VERSION = 1
OPSET = 17
# Parity of ONNX Runtime against PyTorch eager on the config's example inputs (see check_parity).
FP32_RTOL = 1e-4
FP16_ATOL = 5e-2  # fp16 compute: waypoints (metres) and logits within 5 cm / 0.05


@dataclass(frozen=True)
class GraphSpec:
    """One exported graph: which wrapper, its I/O names and its example inputs."""

    suffix: str  # "" for the main file, ".text", ".prompt"
    wrapper: type[nn.Module]
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    example: str  # name of the model_config function producing example inputs


GRAPHS = (
    GraphSpec("", StepGraph, mc.STEP_INPUTS, mc.STEP_OUTPUTS, "example_step_inputs"),
    GraphSpec(".text", TextGraph, mc.TEXT_INPUTS, mc.TEXT_OUTPUTS, "example_text_inputs"),
    GraphSpec(".prompt", PromptGraph, mc.PROMPT_INPUTS, mc.PROMPT_OUTPUTS, "example_prompt_inputs"),
)


class _Fp16Compute(nn.Module):
    """Runs a wrapper in float16 while keeping float32 graph inputs and outputs (the server is unchanged)."""

    def __init__(self, inner: nn.Module):
        super().__init__()
        self.inner = inner

    def forward(self, *args: torch.Tensor) -> tuple[torch.Tensor, ...]:
        cast = [a.half() if a.dtype == torch.float32 else a for a in args]
        outs = self.inner(*cast)
        return tuple(o.float() if o.dtype == torch.float16 else o for o in outs)


def graph_paths(out: Path) -> dict[str, Path]:
    """The three file paths for a main file name: uss.onnx -> uss.onnx, uss.text.onnx, uss.prompt.onnx."""
    stem = out.name[: -len(".onnx")] if out.name.endswith(".onnx") else out.name
    return {g.suffix: out.with_name(f"{stem}{g.suffix}.onnx") for g in GRAPHS}


def build_model(
    config: str,
    checkpoint: str | None = None,
    vision_ckpt: str | None = None,
    text_ckpt: str | None = None,
    seed: int = 0,
    memory_length: int | None = None,
) -> tuple[USS, dict]:
    """The model to export and its provenance record. `memory_length` overrides the checkpoint's bank size
    (the memory's weights do not depend on it): the inference-time ablation "same weights, no memory" at 0."""
    provenance: dict = {"seed": seed, "vision_ckpt": None, "text_ckpt": None, "source": None}
    if memory_length is not None and not memory_length >= 0:
        raise ValueError(f"memory_length: expected >= 0 frames, got {memory_length!r}")
    if checkpoint:
        ckpt = load_training_checkpoint(checkpoint)
        cfg = ckpt.config
        if config and config != cfg.name:
            raise SystemExit(f"--config {config} disagrees with the checkpoint's config {cfg.name!r}")
        if memory_length is not None and memory_length != cfg.memory_length:
            provenance["memory_length_override"] = {"trained": cfg.memory_length, "served": memory_length}
            cfg = cfg.replace(memory_length=memory_length)
        torch.manual_seed(seed)
        model = USS(cfg, ckpt.objective)
        model.load_state_dict(ckpt.model_state, strict=True)
        provenance.update(weights="checkpoint", trained=True, source=os.path.basename(checkpoint))
        provenance.update(_without_folders(ckpt.meta))
    else:
        cfg = mc.get_config(config)
        if memory_length is not None:
            cfg = cfg.replace(memory_length=memory_length)
        torch.manual_seed(seed)
        model = USS(cfg)
        provenance.update(weights="seeded-random", trained=False)
    if vision_ckpt:
        model.load_pretrained_vision(vision_ckpt)
        provenance["vision_ckpt"] = os.path.basename(vision_ckpt)
    if text_ckpt:
        model.load_pretrained_text(text_ckpt)
        provenance["text_ckpt"] = os.path.basename(text_ckpt)
    if not checkpoint and (vision_ckpt or text_ckpt):
        provenance["weights"] = "pretrained-encoders-random-heads"
    return model.eval(), provenance


def _without_folders(meta: dict) -> dict:
    """Training meta for a model file: the checkpoint keeps its data folders and initial checkpoint resolved (to
    check a resume); a model that ships names them only, in its own stage identity and in its init's."""
    meta = copy.deepcopy(meta)
    for holder in (meta, meta.get("init_meta") or {}):
        identity = holder.get("identity")
        if isinstance(identity, dict):
            identity["data"] = [Path(d).name for d in identity.get("data") or []]
            if identity.get("init"):
                identity["init"] = Path(identity["init"]).name
    return meta


def metadata(cfg: mc.USSConfig, paths: dict[str, Path], provenance: dict, fp16: bool) -> dict:
    return {
        "format_version": FORMAT_VERSION,
        "config": cfg.to_dict(),
        "graphs": {"text": paths[".text"].name, "prompt": paths[".prompt"].name},
        "provenance": {
            **provenance,
            "fp16": fp16,
            "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            "torch": torch.__version__,
            "exporter": f"uss-export {FORMAT_VERSION}",
            "git_commit": _git_commit(),
        },
        "tokenizer": {
            "kind": "clip-bpe",
            "vocab_sha256": vocab_sha256(),
            "context_length": cfg.text.context_length,
            "max_nouns": cfg.max_text_nouns,
        },
        "prompt_types": list(mc.PROMPT_TYPES),
        "preprocess": {
            "size": [cfg.image_size, cfg.image_size],
            "mean": list(cfg.image_mean),
            "std": list(cfg.image_std),
            "resize": "bilinear-antialias",
        },
    }


def _git_commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            cwd=Path(__file__).resolve().parent,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def export_graph(wrapper: nn.Module, spec: GraphSpec, example: dict[str, np.ndarray], path: Path) -> None:
    inputs = spec.inputs
    args = tuple(torch.from_numpy(np.ascontiguousarray(example[name])) for name in inputs)
    # Constant folding is left to ONNX Runtime at load time: the file then holds exactly the parameters
    # (and registered buffers) under their module names, which is what the weight-count checks read.
    with warnings.catch_warnings():
        # The tracer warns about every Python-level shape check in the model; they hold for the contract's
        # shapes, and the parity check below compares the graph against eager on them.
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        warnings.filterwarnings("ignore", message="Exporting aten::index operator")
        warnings.filterwarnings("ignore", message=".*legacy TorchScript-based ONNX export")
        _trace(wrapper, spec, args, path, inputs)


def _trace(wrapper: nn.Module, spec: GraphSpec, args: tuple, path: Path, inputs: tuple[str, ...]) -> None:
    torch.onnx.export(
        wrapper,
        args,
        str(path),
        input_names=list(inputs),
        output_names=list(spec.outputs),
        dynamic_axes={name: {0: "b"} for name in (*inputs, *spec.outputs)},
        opset_version=OPSET,
        do_constant_folding=False,
        dynamo=False,
    )


def check_parity(wrapper: nn.Module, spec: GraphSpec, example: dict[str, np.ndarray], path: Path, fp16: bool) -> float:
    """Largest deviation of ONNX Runtime from eager on the example inputs; raises when out of tolerance."""
    import onnxruntime as ort

    inputs = spec.inputs
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = session.run(list(spec.outputs), {name: example[name] for name in inputs})
    with torch.no_grad():
        want = wrapper(*(torch.from_numpy(example[name]) for name in inputs))
    worst = 0.0
    for name, g, w in zip(spec.outputs, got, want, strict=True):
        w = w.numpy()
        if g.dtype == np.bool_:
            if not np.array_equal(g, w):
                raise RuntimeError(f"{path.name}: output {name} differs from eager")
            continue
        err = np.abs(g - w)
        if fp16:
            bad, dev = bool(err.max(initial=0) > FP16_ATOL), float(err.max(initial=0))
        else:
            # relative to each element plus the tensor's scale, so near-zero elements do not dominate:
            # dev <= rtol  <=>  |got - want| <= rtol * (|want| + max|want|)
            scale = max(float(np.abs(w).max(initial=0)), 1e-6)
            dev = float((err / (np.abs(w) + scale)).max(initial=0))
            bad = dev > FP32_RTOL
        worst = max(worst, dev)
        if bad:
            raise RuntimeError(f"{path.name}: output {name} deviates from eager by {dev:.3g}")
    return worst


def export_model(model: USS, out: Path, provenance: dict, fp16: bool = False, verify: bool = True) -> dict[str, Path]:
    """Write the three graphs for `model` next to `out`; returns their paths by suffix."""
    cfg = model.cfg
    out.parent.mkdir(parents=True, exist_ok=True)
    paths = graph_paths(out)
    # fp16 applies to the step graph only: it is the one that runs every control step; the text and prompt
    # graphs run once per prompt, so they stay float32 (and the text tower's fp32 masks need no rework).
    half = copy.deepcopy(model).half() if fp16 else None
    for spec in GRAPHS:
        step_fp16 = fp16 and spec.suffix == ""
        wrapper = _Fp16Compute(spec.wrapper(half)) if step_fp16 else spec.wrapper(model)
        wrapper = wrapper.eval()
        example = getattr(mc, spec.example)(cfg)
        export_graph(wrapper, spec, example, paths[spec.suffix])
        if verify:
            dev = check_parity(wrapper, spec, example, paths[spec.suffix], step_fp16)
            kind = "max abs" if step_fp16 else "max rel"
            print(f"  {paths[spec.suffix].name}: ONNX Runtime vs eager {kind} deviation {dev:.2e}", file=sys.stderr)
    main = onnx.load(str(paths[""]))
    entry = main.metadata_props.add()
    entry.key = "uss"
    entry.value = json.dumps(metadata(cfg, paths, provenance, fp16), sort_keys=True)
    onnx.save(main, str(paths[""]), save_as_external_data=False)
    return paths


def read_metadata(path: str | os.PathLike) -> dict:
    """The "uss" metadata of a main graph file."""
    model = onnx.load(str(path), load_external_data=False)
    for prop in model.metadata_props:
        if prop.key == "uss":
            return json.loads(prop.value)
    raise ValueError(f"{path} has no 'uss' metadata: not a uss-export file")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="uss-export",
        description="Export a USS model to the ONNX graphs uss-serve runs (world model left out). "
        "Without --checkpoint the weights are seeded random and the files say so.",
    )
    parser.add_argument("--config", default="tiny", help=f"model config: {', '.join(mc.CONFIGS)} (default tiny)")
    parser.add_argument("--checkpoint", help="training checkpoint written by uss-train (config taken from it)")
    parser.add_argument("--vision-ckpt", help="PE-Spatial checkpoint (PE-Spatial-B16-512.pt) for the image encoder")
    parser.add_argument("--text-ckpt", help="PE-Core checkpoint (e.g. PE-Core-B16-224.pt) for the text tower")
    parser.add_argument("--fp16", action="store_true", help="float16 compute in the step graph (float32 I/O)")
    parser.add_argument("--seed", type=int, default=0, help="seed for random initialisation (default 0)")
    parser.add_argument("--no-verify", action="store_true", help="skip the ONNX Runtime vs PyTorch parity check")
    parser.add_argument(
        "--evaluation",
        type=Path,
        default=None,
        help="JSON of evaluation figures (e.g. uss-eval tables) to carry in the model's provenance",
    )
    parser.add_argument(
        "--memory-length",
        type=int,
        default=None,
        help="memory-bank frames to serve with (default: the checkpoint's; 0 = only the prompt "
        "anchor, the inference-time 'no memory' ablation of a trained model)",
    )
    parser.add_argument("--out", required=True, type=Path, help="main graph file, e.g. uss.onnx")
    args = parser.parse_args(argv)
    if not args.out.name.endswith(".onnx"):
        parser.error(f"--out must end in .onnx, got {args.out.name!r}")
    try:
        model, provenance = build_model(
            args.config, args.checkpoint, args.vision_ckpt, args.text_ckpt, args.seed, args.memory_length
        )
    except (KeyError, FileNotFoundError, ValueError) as exc:
        parser.error(str(exc.args[0] if isinstance(exc, KeyError) else exc))
    if args.evaluation is not None:
        try:
            provenance["evaluation"] = json.loads(args.evaluation.read_text())
        except (OSError, ValueError) as exc:
            parser.error(f"--evaluation: expected a readable JSON file, got {args.evaluation} ({exc})")
    print(f"uss-export: config {model.cfg.name}, weights {provenance['weights']}", file=sys.stderr)
    if not provenance.get("trained"):
        print(
            "uss-export: WARNING: these weights are UNTRAINED (seeded random); the model will not track.",
            file=sys.stderr,
        )
    paths = export_model(model, args.out, provenance, fp16=args.fp16, verify=not args.no_verify)
    for path in paths.values():
        print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
