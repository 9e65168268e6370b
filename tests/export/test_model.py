"""The USS PyTorch model: graph-contract shapes, masking, geometry gating, prompt types, ONNX parity, weights.

All on the `tiny` config (or smaller variants of it) with seeded random weights; every check is a
behaviour of the forward pass that a wrong implementation would break.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch
import torch.nn.functional as F
from uss_export.model import USS, PromptGraph, StepGraph, TextGraph
from uss_export.prompts import adaptive_pool_matrix, pad_prompt, point_pseudo_box, roi_align_tokens
from uss_export.recipe import Objective

from uss_serve import model_config as mc

CFG = mc.get_config("tiny")
GRAPHS = {
    "step": (StepGraph, mc.STEP_INPUTS, mc.STEP_OUTPUTS, lambda cfg, b: mc.example_step_inputs(cfg, batch=b)),
    "text": (TextGraph, mc.TEXT_INPUTS, mc.TEXT_OUTPUTS, lambda cfg, b: mc.example_text_inputs(cfg, batch=b)),
    "prompt": (PromptGraph, mc.PROMPT_INPUTS, mc.PROMPT_OUTPUTS, lambda cfg, b: mc.example_prompt_inputs(cfg, batch=b)),
}
ONNX_REL_TOL = 1e-4  # max |ort - eager| <= 1e-4 * max |eager|, per output


PAPER = Objective()


def build(cfg: mc.USSConfig = CFG, seed: int = 0, objective: Objective = PAPER, init: str = "trunc_normal") -> USS:
    """A seeded model with the paper's objective: its world model and EMA pathway included (training-only)."""
    torch.manual_seed(seed)
    return USS(cfg, objective, init).eval()


@pytest.fixture(scope="module")
def model() -> USS:
    return build()


def tensors(inputs: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in inputs.items()}


def step(model: USS, inputs: dict[str, torch.Tensor]):
    with torch.no_grad():
        return model.step(**{name: inputs[name] for name in mc.STEP_INPUTS})


def assert_same(a: torch.Tensor, b: torch.Tensor) -> None:
    torch.testing.assert_close(a, b, rtol=0, atol=1e-6)


def assert_differs(a: torch.Tensor, b: torch.Tensor) -> None:
    # Seeded-random weights (std 0.02) pass small signals; float32 noise of a re-run is ~1e-7 on these outputs.
    assert (a - b).abs().max() > 1e-5, "expected the change to reach the output"


# --- contract shapes ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("batch", [1, 2])
@pytest.mark.parametrize("graph", list(GRAPHS))
def test_wrappers_give_the_contract_shapes(model: USS, graph: str, batch: int) -> None:
    wrapper_cls, input_names, output_names, example = GRAPHS[graph]
    inputs = tensors(example(CFG, batch))
    with torch.no_grad():
        outputs = wrapper_cls(model)(*(inputs[n] for n in input_names))
    b, v, p, c, l, m = batch, CFG.views, CFG.num_tokens, CFG.dim, CFG.prompt_length, CFG.num_waypoints
    expected = {
        "waypoints": (b, m, 2),
        "presence_logits": (b, v),
        "frame_tokens": (b, v, p, c),
        "target_logits": (b, v, p),
        "prompt_tokens": (b, l, c),
        "prompt_mask": (b, l),
        "box_tokens": (b, CFG.box_tokens, c),
        "point_tokens": (b, CFG.point_tokens, c),
        "mask_anchor": (b, p, c),
    }
    assert len(outputs) == len(output_names)
    for name, out in zip(output_names, outputs, strict=True):
        assert tuple(out.shape) == expected[name], name
        assert out.dtype == (torch.bool if name == "prompt_mask" else torch.float32), name
        assert torch.isfinite(out.float()).all(), name


def test_text_prompt_is_pooled_then_nouns_then_zero_padding(model: USS) -> None:
    inputs = tensors(mc.example_text_inputs(CFG, batch=1))
    with torch.no_grad():
        tokens, mask = model.encode_text(**inputs)
    kept = 1 + int(inputs["noun_mask"].sum())
    assert mask[0, :kept].all() and not mask[0, kept:].any()
    assert (tokens[0, kept:] == 0).all() and (tokens[0, :kept].abs().sum(-1) > 0).all()


def test_memory_length_zero_keeps_only_the_anchor_slot() -> None:
    cfg = CFG.replace(memory_length=0)
    model = build(cfg)
    inputs = tensors(mc.example_step_inputs(cfg))
    assert inputs["memory"].shape[2] == 1
    out = step(model, inputs)
    assert out.waypoints.shape == (1, cfg.num_waypoints, 2) and torch.isfinite(out.waypoints).all()
    anchored = dict(inputs, memory_valid=torch.ones(1, 1, dtype=torch.bool))
    assert_differs(step(model, anchored).waypoints, out.waypoints)


# --- masking ---------------------------------------------------------------------------------------------------


def test_invalid_memory_slots_do_not_change_the_outputs(model: USS) -> None:
    inputs = tensors(mc.example_step_inputs(CFG, filled=3))
    valid = inputs["memory_valid"][0]
    assert valid.any() and not valid.all()
    base = step(model, inputs)
    scrambled = inputs["memory"].clone()
    scrambled[:, :, ~valid] = 100 * torch.randn_like(scrambled[:, :, ~valid])
    out = step(model, dict(inputs, memory=scrambled))
    assert_same(out.waypoints, base.waypoints)
    assert_same(out.presence_logits, base.presence_logits)
    # ... while a valid slot's contents do matter
    changed = inputs["memory"].clone()
    changed[:, :, 0] = torch.randn_like(changed[:, :, 0])  # not a uniform shift: LayerNorm would remove that
    assert_differs(step(model, dict(inputs, memory=changed)).waypoints, base.waypoints)


def test_memory_ages_matter_except_for_the_anchor_slot(model: USS) -> None:
    inputs = tensors(mc.example_step_inputs(CFG, filled=3))
    inputs["memory_valid"][:, -1] = True  # a mask anchor is present
    base = step(model, inputs)
    older = inputs["memory_age"].clone()
    older[:, 0] += 5
    assert_differs(step(model, dict(inputs, memory_age=older)).waypoints, base.waypoints)
    anchor_older = inputs["memory_age"].clone()
    anchor_older[:, -1] += 50  # the anchor carries a learned embedding, not a time code
    assert_same(step(model, dict(inputs, memory_age=anchor_older)).waypoints, base.waypoints)


def test_padded_prompt_tokens_do_not_change_the_outputs(model: USS) -> None:
    inputs = tensors(mc.example_step_inputs(CFG))
    mask = inputs["prompt_mask"]
    base = step(model, inputs)
    junk = inputs["prompt_tokens"].clone()
    junk[~mask] = 50 * torch.randn_like(junk[~mask])
    out = step(model, dict(inputs, prompt_tokens=junk))
    assert_same(out.waypoints, base.waypoints)
    assert_same(out.presence_logits, base.presence_logits)
    real = inputs["prompt_tokens"].clone()
    real[mask] = torch.randn_like(real[mask])
    assert_differs(step(model, dict(inputs, prompt_tokens=real)).waypoints, base.waypoints)


def test_poses_have_no_effect_without_geometry(model: USS) -> None:
    inputs = tensors(mc.example_step_inputs(CFG))
    other_rig = {"poses": torch.randn_like(inputs["poses"]), "intrinsics": torch.zeros_like(inputs["intrinsics"])}
    off = dict(inputs, geometry_valid=torch.zeros(1, dtype=torch.bool))
    base = step(model, off)
    assert_same(step(model, dict(off, **other_rig)).waypoints, base.waypoints)  # zero focal lengths included
    # with geometry on, the PETR code is used and the poses matter
    on = step(model, inputs)
    assert_differs(on.waypoints, base.waypoints)
    turned = torch.from_numpy(mc.default_poses(CFG.views)[[1, 2, 0]])[None]  # the same cameras, mounted rotated
    # S_t: at seeded-random init the geometry moves the plan itself by only ~1e-5 m
    assert_differs(step(model, dict(inputs, poses=turned)).state, on.state)


def test_code_on_tokens_reaches_the_values_and_stays_off_without_geometry() -> None:
    """petr_on_tokens adds the code to the decoder's values too (same weights, other output); with geometry
    off the code is zero, so both placements give the same plan."""
    keys_only, on_tokens = build(CFG.replace(petr_on_tokens=False)), build(CFG.replace(petr_on_tokens=True))
    on_tokens.load_state_dict(keys_only.state_dict())
    inputs = tensors(mc.example_step_inputs(CFG))
    assert_differs(step(on_tokens, inputs).state, step(keys_only, inputs).state)
    off = dict(inputs, geometry_valid=torch.zeros(1, dtype=torch.bool))
    assert_same(step(on_tokens, off).waypoints, step(keys_only, off).waypoints)
    for planner_init in ("trunc_normal", "xavier"):
        build(CFG, init=planner_init)
    with pytest.raises(ValueError, match="planner_init"):
        build(CFG, init="orthogonal")


def test_presence_logits_are_per_view(model: USS) -> None:
    assert CFG.presence_from_tokens  # the presence is view 1's most target-like token's logit
    inputs = tensors(mc.example_step_inputs(CFG))
    base = step(model, inputs)
    images = inputs["images"].clone()
    images[:, 1] = torch.flip(images[:, 1], dims=[-1])
    out = step(model, dict(inputs, images=images))
    assert_differs(out.presence_logits[:, 1], base.presence_logits[:, 1])
    assert_differs(out.frame_tokens[:, 1], base.frame_tokens[:, 1])
    assert_same(out.frame_tokens[:, 0], base.frame_tokens[:, 0])  # the encoder runs per view


# --- prompt types ----------------------------------------------------------------------------------------------


def test_each_prompt_type_steers_the_plan_differently(model: USS) -> None:
    cfg = CFG
    inputs = tensors(mc.example_step_inputs(cfg, filled=0))
    inputs["prompt_mask"][:] = False
    inputs["prompt_tokens"][:] = 0
    first = step(model, inputs).frame_tokens[:, 0]  # [1, p, c], the prompted view
    hw = cfg.image_size
    box = torch.tensor([[0.3 * hw, 0.2 * hw, 0.6 * hw, 0.9 * hw]])
    mask = torch.zeros(1, 1, hw, hw)
    mask[..., int(0.2 * hw) : int(0.9 * hw), int(0.3 * hw) : int(0.6 * hw)] = 1
    with torch.no_grad():
        text_tokens, text_mask = model.encode_text(**tensors(mc.example_text_inputs(cfg)))
        box_tokens, point_tokens, anchor = model.encode_spatial(
            roi_align_tokens(first, box, cfg.box_roi, cfg),
            roi_align_tokens(
                first, point_pseudo_box(torch.tensor([[0.45 * hw, 0.5 * hw]]), cfg.point_box_px), cfg.point_roi, cfg
            ),
            mask,
            first,
        )
    prompts = {
        "text": (text_tokens, text_mask),
        "box": pad_prompt(box_tokens, cfg.prompt_length),
        "point": pad_prompt(point_tokens, cfg.prompt_length),
    }
    plans = {
        kind: step(model, dict(inputs, prompt_tokens=t, prompt_mask=m)).waypoints for kind, (t, m) in prompts.items()
    }
    memory = inputs["memory"].clone()
    memory[:, :, -1] = anchor[:, None]  # every view's anchor slot
    valid = inputs["memory_valid"].clone()
    valid[:, -1] = True
    plans["mask"] = step(model, dict(inputs, memory=memory, memory_valid=valid)).waypoints
    kinds = list(plans)
    for i, a in enumerate(kinds):
        for b in kinds[i + 1 :]:
            assert_differs(plans[a], plans[b])


def test_adaptive_pool_matrix_matches_torch_adaptive_pooling() -> None:
    for in_side, out_side in ((7, 3), (5, 2), (7, 7), (4, 1)):
        x = torch.randn(2, 6, in_side, in_side)
        want = F.adaptive_avg_pool2d(x, out_side).flatten(2).transpose(1, 2)  # [b, t, c]
        got = adaptive_pool_matrix(in_side, out_side) @ x.flatten(2).transpose(1, 2)
        torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-6)


def test_pad_prompt_and_point_pseudo_box() -> None:
    tokens, mask = pad_prompt(torch.ones(2, 4, 3), 9)
    assert tokens.shape == (2, 9, 3) and mask[:, :4].all() and not mask[:, 4:].any() and (tokens[:, 4:] == 0).all()
    with pytest.raises(ValueError, match="tokens"):
        pad_prompt(torch.ones(1, 10, 3), 9)
    box = point_pseudo_box(torch.tensor([[50.0, 60.0]]), 40.0)
    assert box.tolist() == [[30.0, 40.0, 70.0, 80.0]]


def test_petr_points_follow_the_camera_rig(model: USS) -> None:
    """The principal-point ray of the front camera runs along robot +x, the left camera's along +y."""
    cfg = CFG
    petr = model.representation.petr
    intrinsics = torch.from_numpy(mc.default_intrinsics(cfg))[None].expand(2, -1)  # cx = cy = 64 px
    poses = torch.from_numpy(mc.default_poses(2))  # front, left (+90 deg yaw); 1.2 m up
    centre = (cfg.grid // 2) * cfg.grid + cfg.grid // 2  # the token at pixel (64, 64)
    points = petr.points(intrinsics, poses)[:, centre]  # [2, k, 3] metres
    d = petr.depths
    torch.testing.assert_close(points[0], torch.stack([d, 0 * d, torch.full_like(d, 1.2)], -1), atol=1e-5, rtol=0)
    torch.testing.assert_close(points[1], torch.stack([0 * d, d, torch.full_like(d, 1.2)], -1), atol=1e-5, rtol=0)
    assert d[0] == pytest.approx(cfg.petr_depth_min) and d[-1] < cfg.petr_depth_max
    assert (d.diff().diff() > 0).all()  # linear-increasing spacing


# --- ONNX parity -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("graph", list(GRAPHS))
def test_onnx_matches_eager_at_batch_1_and_2(model: USS, graph: str, tmp_path: Path) -> None:
    wrapper_cls, input_names, output_names, example = GRAPHS[graph]
    wrapper = wrapper_cls(model).eval()
    path = tmp_path / f"{graph}.onnx"
    trace_inputs = tensors(example(CFG, 1))
    torch.onnx.export(
        wrapper,
        tuple(trace_inputs[n] for n in input_names),
        str(path),
        input_names=list(input_names),
        output_names=list(output_names),
        dynamic_axes={n: {0: "b"} for n in (*input_names, *output_names)},
        opset_version=17,
        dynamo=False,
    )
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for batch in (1, 2):
        inputs = example(CFG, batch)
        if graph == "step" and batch == 2:  # two different sessions: other frames, memory fill and geometry
            inputs["images"][1] = np.flip(inputs["images"][1], axis=-1)
            inputs["memory_valid"][1, :5] = True
            inputs["geometry_valid"][1] = False
        got = session.run(list(output_names), {n: inputs[n] for n in input_names})
        with torch.no_grad():
            want = wrapper(*(tensors(inputs)[n] for n in input_names))
        for name, g, w in zip(output_names, got, want, strict=True):
            w = w.numpy()
            assert g.shape == w.shape, name
            if w.dtype == np.bool_:
                assert np.array_equal(g, w), name
            else:
                assert np.abs(g - w).max() <= ONNX_REL_TOL * np.abs(w).max(), f"{graph}/{name} at batch {batch}"


# --- weights -----------------------------------------------------------------------------------------------------


def test_inference_parameters_leave_out_the_world_model_and_ema(model: USS) -> None:
    inference = dict(model.inference_named_parameters())
    everything = dict(model.named_parameters())
    assert set(inference) <= set(everything)
    assert not [n for n in inference if n.startswith(("world_model.", "ema_pathway."))]
    rest = set(everything) - set(inference)
    assert rest and all(n.startswith(("world_model.", "ema_pathway.")) for n in rest)
    assert model.count_inference_parameters() == sum(p.numel() for p in inference.values())
    # the EMA pathway mirrors the online representation pathway, name for name
    ema = {n.removeprefix("ema_pathway.") for n in rest if n.startswith("ema_pathway.")}
    assert ema == {n for n, _ in model.representation.named_parameters()}
    assert not any(p.requires_grad for p in model.ema_pathway.parameters())
    plain = build(CFG, objective=Objective(lambda_wm=0.0))
    assert plain.world_model is None and plain.ema_pathway is None
    assert plain.count_inference_parameters() == sum(p.numel() for p in plain.parameters())
    assert plain.count_inference_parameters() == model.count_inference_parameters()


def test_weights_are_deterministic_under_a_seed() -> None:
    cfg = CFG.replace(memory_length=2)
    a, b, c = build(cfg, seed=1).state_dict(), build(cfg, seed=1).state_dict(), build(cfg, seed=2).state_dict()
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not torch.equal(a["representation.proj.weight"], c["representation.proj.weight"])
    # the EMA target starts as an exact copy of the online pathway
    online = [k.removeprefix("representation.") for k in a if k.startswith("representation.")]
    assert online and all(torch.equal(a[f"ema_pathway.{k}"], a[f"representation.{k}"]) for k in online)


def test_bad_inputs_name_the_argument(model: USS) -> None:
    inputs = tensors(mc.example_step_inputs(CFG))
    with pytest.raises(ValueError, match=r"images: expected shape \[b, 3, 3, 128, 128\], got \[1, 3, 3, 64, 64\]"):
        step(model, dict(inputs, images=inputs["images"][..., :64, :64]))
    with pytest.raises(ValueError, match="prompt_mask: expected dtype torch.bool"):
        step(model, dict(inputs, prompt_mask=inputs["prompt_mask"].float()))
    with pytest.raises(ValueError, match="memory: expected shape"):
        step(model, dict(inputs, memory=inputs["memory"][:, :, :3]))
    with pytest.raises(ValueError, match="poses"):
        step(model, dict(inputs, poses=inputs["poses"][..., :4]))
    text = tensors(mc.example_text_inputs(CFG))
    with pytest.raises(ValueError, match="noun_mask"):
        model.encode_text(text["token_ids"], text["noun_index"], text["noun_index"])
