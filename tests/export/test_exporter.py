"""uss-export: the three graphs, their metadata, and ONNX Runtime vs PyTorch eager parity.

Parity runs the same session twice — once through the exported graphs under ONNX Runtime, once through
the PyTorch wrappers — with the same numpy memory ring buffer and the same RoIAlign, so any difference
comes from the graphs alone. A 20-step rollout lets the memory fill up (and wrap for short memories).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from torchvision.ops import roi_align
from uss_export.exporter import GRAPHS, build_model, export_model, main, read_metadata
from uss_export.model import USS, PromptGraph, StepGraph, TextGraph
from uss_export.recipe import Objective

from uss_serve import model_config as mc
from uss_serve.tokenizer import ClipTokenizer

WRAPPERS = {"": StepGraph, ".text": TextGraph, ".prompt": PromptGraph}
SPECS = {g.suffix: g for g in GRAPHS}
ROLLOUT_STEPS = 20


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[torch.nn.Module, dict[str, Path]]:
    _, provenance = build_model("tiny", seed=0)
    torch.manual_seed(0)  # as trained: every training-only part present, which the export must leave out
    model = USS(mc.get_config("tiny"), Objective(lambda_token=1.0, lambda_pos=1.0)).eval()
    # Fresh init has many identical tensors (zero biases, unit norms) which the exporter stores once; jitter
    # every weight so each parameter is distinct and the weight-count check below is exact.
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for param in model.parameters():
            param.add_(0.01 * torch.randn(param.shape, generator=gen))
    paths = export_model(model, tmp_path_factory.mktemp("onnx") / "uss.onnx", provenance)
    return model, paths


class EagerRunner:
    def __init__(self, model: torch.nn.Module):
        self.wrappers = {suffix: cls(model).eval() for suffix, cls in WRAPPERS.items()}

    def __call__(self, suffix: str, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        spec = SPECS[suffix]
        with torch.no_grad():
            outs = self.wrappers[suffix](*(torch.from_numpy(np.ascontiguousarray(inputs[n])) for n in spec.inputs))
        return {name: o.numpy() for name, o in zip(spec.outputs, outs, strict=True)}


class OrtRunner:
    def __init__(self, paths: dict[str, Path]):
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 2
        cpu = ["CPUExecutionProvider"]
        self.sessions = {s: ort.InferenceSession(str(p), opts, providers=cpu) for s, p in paths.items()}

    def __call__(self, suffix: str, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        spec = SPECS[suffix]
        outs = self.sessions[suffix].run(list(spec.outputs), {n: inputs[n] for n in spec.inputs})
        return dict(zip(spec.outputs, outs, strict=True))


class RingMemory:
    """A plain numpy ring buffer with the graph contract's layout (anchor = last slot, age 1 = last push)."""

    def __init__(self, cfg: mc.USSConfig):
        self.cfg = cfg
        self.memory = np.zeros((1, cfg.views, cfg.memory_slots, cfg.num_tokens, cfg.dim), np.float32)
        self.written = np.full(cfg.memory_slots, -1, np.int64)  # frame index each slot holds
        self.frame = 0

    def push(self, frame_tokens: np.ndarray) -> None:
        if self.cfg.memory_length:
            slot = self.frame % self.cfg.memory_length
            self.memory[0, :, slot] = frame_tokens[0]
            self.written[slot] = self.frame
        self.frame += 1

    def set_anchor(self, anchor: np.ndarray) -> None:
        self.memory[0, :, -1] = anchor[0]
        self.written[-1] = self.frame

    def inputs(self) -> dict[str, np.ndarray]:
        valid = self.written >= 0
        age = np.where(valid, self.frame - self.written, 0).astype(np.float32)
        return {"memory": self.memory, "memory_age": age[None], "memory_valid": valid[None]}


def spatial_roi(cfg: mc.USSConfig, frame_tokens: np.ndarray, box: np.ndarray, side: int) -> np.ndarray:
    grid = torch.from_numpy(frame_tokens).reshape(1, cfg.grid, cfg.grid, cfg.dim).permute(0, 3, 1, 2)
    boxes = torch.from_numpy(np.concatenate([[0.0], box]).astype(np.float32))[None]
    scale = 1.0 / cfg.vision.patch_size
    out = roi_align(grid.contiguous(), boxes, side, scale, cfg.roi_sampling_ratio, cfg.roi_aligned)
    return out.numpy()


def run_session(run, cfg: mc.USSConfig, prompt: str, frames: list[np.ndarray]) -> list[dict[str, np.ndarray]]:
    """Encode a prompt on frames[0] (view 0), then step through all frames; returns every step's outputs."""
    memory = RingMemory(cfg)
    geometry = {k: v for k, v in mc.example_step_inputs(cfg).items() if k in ("intrinsics", "poses", "geometry_valid")}
    l, c = cfg.prompt_length, cfg.dim
    prompt_tokens, prompt_mask = np.zeros((1, l, c), np.float32), np.zeros((1, l), bool)

    def step(images: np.ndarray) -> dict[str, np.ndarray]:
        out = run(
            "",
            {
                "images": images,
                "prompt_tokens": prompt_tokens,
                "prompt_mask": prompt_mask,
                **memory.inputs(),
                **geometry,
            },
        )
        return out

    if prompt == "text":
        tokenizer = ClipTokenizer(context_length=cfg.text.context_length)
        tp = tokenizer.prompt("follow the woman in the red shirt", cfg.max_text_nouns)
        out = run(
            ".text",
            {"token_ids": tp.token_ids[None], "noun_index": tp.noun_index[None], "noun_mask": tp.noun_mask[None]},
        )
        prompt_tokens, prompt_mask = out["prompt_tokens"], out["prompt_mask"]
    else:
        first = step(frames[0])["frame_tokens"][:, 0]  # [1, p, c] of the prompted view
        hw = cfg.image_size
        box = np.array([0.3 * hw, 0.2 * hw, 0.6 * hw, 0.9 * hw], np.float32)
        half = cfg.point_box_px / 2
        point_box = np.array([0.45 * hw - half, 0.5 * hw - half, 0.45 * hw + half, 0.5 * hw + half], np.float32)
        mask = np.zeros((1, 1, hw, hw), np.float32)
        mask[..., int(0.2 * hw) : int(0.9 * hw), int(0.3 * hw) : int(0.6 * hw)] = 1.0
        out = run(
            ".prompt",
            {
                "box_roi": spatial_roi(cfg, first[0], box, cfg.box_roi),
                "point_roi": spatial_roi(cfg, first[0], point_box, cfg.point_roi),
                "mask": mask,
                "frame_tokens": first,
            },
        )
        if prompt in ("box", "point"):
            tokens = out[f"{prompt}_tokens"]
            prompt_tokens[:, : tokens.shape[1]] = tokens
            prompt_mask[:, : tokens.shape[1]] = True
        else:
            memory.set_anchor(out["mask_anchor"])
    results = []
    for images in frames:
        out = step(images)
        memory.push(out["frame_tokens"])
        results.append(out)
    return results


def make_frames(cfg: mc.USSConfig, steps: int) -> list[np.ndarray]:
    rng = np.random.default_rng(3)
    base = rng.uniform(-1, 1, (1, cfg.views, 3, cfg.image_size, cfg.image_size)).astype(np.float32)
    return [np.clip(base + 0.05 * t * rng.standard_normal(base.shape), -1, 1).astype(np.float32) for t in range(steps)]


def assert_step_close(got: dict[str, np.ndarray], want: dict[str, np.ndarray], step: int) -> None:
    for name in ("waypoints", "presence_logits"):
        scale = max(float(np.abs(want[name]).max()), 1e-3)
        np.testing.assert_allclose(
            got[name], want[name], rtol=1e-4, atol=1e-4 * scale, err_msg=f"{name} at step {step}"
        )


@pytest.mark.parametrize("prompt", mc.PROMPT_TYPES)
def test_rollout_parity_per_prompt_type(exported, prompt: str) -> None:
    model, paths = exported
    cfg = model.cfg
    frames = make_frames(cfg, ROLLOUT_STEPS)
    got = run_session(OrtRunner(paths), cfg, prompt, frames)
    want = run_session(EagerRunner(model), cfg, prompt, frames)
    for t, (g, w) in enumerate(zip(got, want, strict=True)):
        assert_step_close(g, w, t)
    # the memory filled up over the rollout, and it changed the plan
    assert not np.allclose(got[0]["waypoints"], got[-1]["waypoints"])


def test_prompt_types_give_different_plans(exported) -> None:
    model, paths = exported
    frames = make_frames(model.cfg, 2)
    runner = OrtRunner(paths)
    plans = {p: run_session(runner, model.cfg, p, frames)[-1]["waypoints"] for p in mc.PROMPT_TYPES}
    for a in mc.PROMPT_TYPES:
        for b in mc.PROMPT_TYPES:
            if a < b:
                assert not np.allclose(plans[a], plans[b]), f"{a} and {b} prompts gave the same plan"


def test_metadata_describes_the_model(exported) -> None:
    model, paths = exported
    meta = read_metadata(paths[""])
    assert meta["format_version"] == 1
    assert mc.USSConfig.from_dict(meta["config"]) == model.cfg
    assert meta["provenance"]["weights"] == "seeded-random" and meta["provenance"]["trained"] is False
    assert meta["prompt_types"] == list(mc.PROMPT_TYPES)
    assert meta["preprocess"]["size"] == [model.cfg.image_size] * 2
    assert meta["tokenizer"]["kind"] == "clip-bpe" and len(meta["tokenizer"]["vocab_sha256"]) == 64
    for key, suffix in (("text", ".text"), ("prompt", ".prompt")):
        assert (paths[""].parent / meta["graphs"][key]) == paths[suffix]
    # the graph I/O is exactly the contract
    for suffix, spec in SPECS.items():
        graph = onnx.load(str(paths[suffix])).graph
        assert tuple(i.name for i in graph.input) == spec.inputs
        assert tuple(o.name for o in graph.output) == spec.outputs


def _initializer_elements(paths: dict[str, Path]) -> dict[str, int]:
    sizes: dict[str, int] = {}
    for path in paths.values():
        for init in onnx.load(str(path)).graph.initializer:
            sizes[init.name] = int(np.prod(init.dims))
    return sizes


def test_world_model_and_ema_are_not_exported(exported) -> None:
    model, paths = exported
    inference = dict(model.inference_named_parameters())
    training_only = {n for n, _ in model.named_parameters()} - set(inference)
    assert training_only, "the model should have training-only (world model, EMA, position head) parameters"
    heads = ("world_model", "ema", "target_position_head")
    assert all(any(h in n for h in heads) for n in training_only)
    exported_sizes = _initializer_elements(paths)
    names = {n.removeprefix("model.") for n in exported_sizes}
    assert not {n for n in names if any(h in n for h in heads)}
    params_in_files = {n: s for n, s in exported_sizes.items() if n.removeprefix("model.") in inference}
    assert sum(params_in_files.values()) == sum(p.numel() for p in inference.values())
    # nothing else heavy rides along: every other initializer is a small constant
    others = {n: s for n, s in exported_sizes.items() if n not in params_in_files}
    assert sum(others.values()) < 0.01 * sum(params_in_files.values()), sorted(others.items())[:5]


def test_fp16_export_within_stated_tolerance(tmp_path: Path, exported) -> None:
    model32, paths32 = exported
    paths16 = export_model(model32, tmp_path / "uss16.onnx", {"weights": "seeded-random"}, fp16=True)
    assert json.loads(onnx.load(str(paths16[""])).metadata_props[0].value)["provenance"]["fp16"] is True
    frames = make_frames(model32.cfg, 5)
    for prompt in ("text", "box"):
        got = run_session(OrtRunner(paths16), model32.cfg, prompt, frames)
        want = run_session(OrtRunner(paths32), model32.cfg, prompt, frames)
        for g, w in zip(got, want, strict=True):
            np.testing.assert_allclose(g["waypoints"], w["waypoints"], atol=5e-2)
            np.testing.assert_allclose(g["presence_logits"], w["presence_logits"], atol=5e-2)
    assert paths16[""].stat().st_size < 0.6 * paths32[""].stat().st_size


def test_cli_labels_untrained_weights_loudly(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    figures = tmp_path / "eval.json"
    figures.write_text(json.dumps({"dt_box": {"SR": 0.0, "episodes": 10}}))
    out = tmp_path / "m.onnx"
    assert main(["--config", "tiny", "--no-verify", "--evaluation", str(figures), "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "UNTRAINED" in err
    provenance = read_metadata(tmp_path / "m.onnx")["provenance"]
    assert provenance["trained"] is False and provenance["evaluation"] == {"dt_box": {"SR": 0.0, "episodes": 10}}
    with pytest.raises(SystemExit):
        main(
            [
                "--config",
                "tiny",
                "--no-verify",
                "--evaluation",
                str(tmp_path / "nope.json"),
                "--out",
                str(tmp_path / "y.onnx"),
            ]
        )
    assert "--evaluation: expected a readable JSON file" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--config", "tinyy", "--out", str(tmp_path / "x.onnx")])
    assert "did you mean tiny" in capsys.readouterr().err
