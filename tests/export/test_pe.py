"""PE towers: checkpoint key layouts, parity with an independent float64 reference written from REFERENCE.md
section 2 (no reuse of the module code), positional-table resize, loader errors, ONNX export parity.

Tolerance: max |ours - reference| / max |reference| <= 1e-5 (the model runs in fp32, the reference in fp64).
"""

from __future__ import annotations

import math
import pickle

import numpy as np
import onnxruntime as ort
import pytest
import torch

from uss_serve.model_config import TextConfig, VisionConfig

pe = pytest.importorskip("uss_export.pe")

VISION = VisionConfig(image_size=128, patch_size=16, width=128, layers=2, heads=2)  # 8x8 grid, head dim 64
TEXT = TextConfig(width=64, layers=2, heads=4, output_dim=32)  # context 32, full CLIP vocabulary
TOL = 1e-5


def rel_err(ours: torch.Tensor | np.ndarray, ref: torch.Tensor | np.ndarray) -> float:
    ours, ref = np.asarray(ours, dtype=np.float64), np.asarray(ref, dtype=np.float64)
    return float(np.abs(ours - ref).max() / np.abs(ref).max())


# --- checkpoints in PE's key layout (written from REFERENCE.md, not from the module) ---------------------


def _normal(gen: torch.Generator, *shape: int, std: float = 0.1, mean: float = 0.0) -> torch.Tensor:
    return torch.randn(*shape, generator=gen) * std + mean


def _block_keys(gen: torch.Generator, prefix: str, c: int, hidden: int) -> dict[str, torch.Tensor]:
    return {
        f"{prefix}ln_1.weight": _normal(gen, c, mean=1.0),
        f"{prefix}ln_1.bias": _normal(gen, c),
        f"{prefix}attn.in_proj_weight": _normal(gen, 3 * c, c),
        f"{prefix}attn.in_proj_bias": _normal(gen, 3 * c),
        f"{prefix}attn.out_proj.weight": _normal(gen, c, c),
        f"{prefix}attn.out_proj.bias": _normal(gen, c),
        f"{prefix}ln_2.weight": _normal(gen, c, mean=1.0),
        f"{prefix}ln_2.bias": _normal(gen, c),
        f"{prefix}mlp.c_fc.weight": _normal(gen, hidden, c),
        f"{prefix}mlp.c_fc.bias": _normal(gen, hidden),
        f"{prefix}mlp.c_proj.weight": _normal(gen, c, hidden, std=0.05),
        f"{prefix}mlp.c_proj.bias": _normal(gen, c),
    }


def pe_vision_state(cfg: VisionConfig, seed: int = 0, grid: int | None = None) -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    c, patch, grid = cfg.width, cfg.patch_size, grid or cfg.grid
    state = {
        "conv1.weight": _normal(gen, c, 3, patch, patch, std=0.05),
        "class_embedding": _normal(gen, c, std=0.5),
        "positional_embedding": _normal(gen, 1 + grid * grid, c, std=0.5),
        "ln_pre.weight": _normal(gen, c, mean=1.0),
        "ln_pre.bias": _normal(gen, c),
    }
    for i in range(cfg.layers):
        state |= _block_keys(gen, f"transformer.resblocks.{i}.", c, int(c * cfg.mlp_ratio))
    return state


def pe_text_state(cfg: TextConfig, seed: int = 1) -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    c = cfg.width
    state = {
        "token_embedding.weight": _normal(gen, cfg.vocab_size, c, std=0.5),
        "positional_embedding": _normal(gen, cfg.context_length, c, std=0.5),
        "ln_final.weight": _normal(gen, c, mean=1.0),
        "ln_final.bias": _normal(gen, c),
        "text_projection": _normal(gen, c, cfg.output_dim),
        "logit_scale": torch.tensor(math.log(100.0)),
    }
    for i in range(cfg.layers):
        state |= _block_keys(gen, f"transformer.resblocks.{i}.", c, int(c * cfg.mlp_ratio))
    return state


# --- independent float64 reference forward ------------------------------------------------------------------


def _layer_norm(x, w, b, eps=1e-5):
    mean = x.mean(-1, keepdim=True)
    var = ((x - mean) ** 2).mean(-1, keepdim=True)
    return (x - mean) / torch.sqrt(var + eps) * w + b


def _rotate_complex(x, angle):
    """x [b, nh, n, hd], angle [n, hd/2]: multiply each (even, odd) pair, read as a complex number, by e^(i angle)."""
    z = torch.view_as_complex(x.reshape(*x.shape[:-1], -1, 2).contiguous())
    return torch.view_as_real(z * torch.polar(torch.ones_like(angle), angle)).reshape(x.shape)


def _ref_block(t, sd, prefix, heads, angle=None, causal=False):
    b, n, c = t.shape
    hd = c // heads
    h = _layer_norm(t, sd[prefix + "ln_1.weight"], sd[prefix + "ln_1.bias"])
    qkv = h @ sd[prefix + "attn.in_proj_weight"].T + sd[prefix + "attn.in_proj_bias"]
    q, k, v = (z.reshape(b, n, heads, hd).transpose(1, 2) for z in qkv.split(c, dim=-1))
    if angle is not None:
        q, k = _rotate_complex(q, angle), _rotate_complex(k, angle)
    logits = q @ k.transpose(-1, -2) / math.sqrt(hd)
    if causal:
        logits = logits + torch.full((n, n), float("-inf"), dtype=t.dtype).triu(1)
    y = (logits.softmax(-1) @ v).transpose(1, 2).reshape(b, n, c)
    t = t + y @ sd[prefix + "attn.out_proj.weight"].T + sd[prefix + "attn.out_proj.bias"]
    h = _layer_norm(t, sd[prefix + "ln_2.weight"], sd[prefix + "ln_2.bias"])
    h = h @ sd[prefix + "mlp.c_fc.weight"].T + sd[prefix + "mlp.c_fc.bias"]
    h = 0.5 * h * (1 + torch.erf(h / math.sqrt(2)))  # exact GELU
    return t + h @ sd[prefix + "mlp.c_proj.weight"].T + sd[prefix + "mlp.c_proj.bias"]


def bilinear_rows(table: np.ndarray, out_h: int, out_w: int) -> np.ndarray:
    """[1 + g*g, c] -> [1 + out_h*out_w, c]: half-pixel bilinear of the patch rows (edge clamped), CLS kept."""
    cls, rows = table[:1], table[1:]
    g = math.isqrt(rows.shape[0])
    grid = rows.reshape(g, g, -1)

    def taps(out: int):
        src = np.maximum((np.arange(out) + 0.5) * g / out - 0.5, 0.0)
        lo = np.minimum(np.floor(src).astype(int), g - 1)
        return lo, np.minimum(lo + 1, g - 1), src - lo

    y0, y1, fy = taps(out_h)
    x0, x1, fx = taps(out_w)
    top = grid[y0][:, x0] * (1 - fx)[None, :, None] + grid[y0][:, x1] * fx[None, :, None]
    bottom = grid[y1][:, x0] * (1 - fx)[None, :, None] + grid[y1][:, x1] * fx[None, :, None]
    out = top * (1 - fy)[:, None, None] + bottom * fy[:, None, None]
    return np.concatenate([cls, out.reshape(out_h * out_w, -1)])


def reference_vision(sd: dict, x: torch.Tensor, cfg: VisionConfig) -> torch.Tensor:
    sd = {k: v.double() for k, v in sd.items()}
    x = x.double()
    b, patch, c = x.shape[0], cfg.patch_size, cfg.width
    gh, gw = x.shape[2] // patch, x.shape[3] // patch
    t = torch.nn.functional.conv2d(x, sd["conv1.weight"], stride=patch).flatten(2).transpose(1, 2)
    t = torch.cat([sd["class_embedding"].expand(b, 1, c), t], dim=1)
    pos = sd["positional_embedding"]
    if pos.shape[0] != 1 + gh * gw:
        pos = torch.from_numpy(bilinear_rows(pos.numpy(), gh, gw))
    t = _layer_norm(t + pos, sd["ln_pre.weight"], sd["ln_pre.bias"])
    # 2D RoPE: pair j < 16 turns with the patch column (1-based), pair j >= 16 with the row; CLS angle 0.
    assert c // cfg.heads == 64, "the reference spells out PE-B's head dim"
    freq = 10000.0 ** (-torch.arange(16, dtype=torch.float64) / 16)
    rows, cols = torch.meshgrid(torch.arange(1, gh + 1), torch.arange(1, gw + 1), indexing="ij")
    angle = torch.cat([cols.reshape(-1, 1) * freq, rows.reshape(-1, 1) * freq], dim=1)  # [p, 32]
    angle = torch.cat([torch.zeros(1, 32, dtype=torch.float64), angle])
    for i in range(cfg.layers):
        t = _ref_block(t, sd, f"transformer.resblocks.{i}.", cfg.heads, angle=angle)
    return t


def reference_text(sd: dict, ids: torch.Tensor, cfg: TextConfig) -> tuple[torch.Tensor, torch.Tensor]:
    sd = {k: v.double() for k, v in sd.items()}
    b, n = ids.shape
    t = sd["token_embedding.weight"][ids] + sd["positional_embedding"][:n]
    for i in range(cfg.layers):
        t = _ref_block(t, sd, f"transformer.resblocks.{i}.", cfg.heads, causal=True)
    t = _layer_norm(t, sd["ln_final.weight"], sd["ln_final.bias"])
    eot = torch.tensor([int(np.argmax(row)) for row in ids.numpy()])
    return t, t[torch.arange(b), eot] @ sd["text_projection"]


def example_ids(batch: int = 3) -> torch.Tensor:
    gen = torch.Generator().manual_seed(5)
    ids = torch.zeros(batch, TEXT.context_length, dtype=torch.int64)
    for row, length in enumerate([5, 12, 30, 2][:batch]):
        ids[row, 0] = 49406
        ids[row, 1 : length - 1] = torch.randint(0, 49406, (length - 2,), generator=gen)
        ids[row, length - 1] = 49407
    return ids


def images(batch: int = 2, size: int = VISION.image_size, seed: int = 3) -> torch.Tensor:
    return torch.rand(batch, 3, size, size, generator=torch.Generator().manual_seed(seed)) * 2 - 1


# --- vision tower ---------------------------------------------------------------------------------------------


def _layouts(state: dict) -> dict[str, object]:
    text = {k: v for k, v in pe_text_state(TextConfig(width=32, layers=1, heads=2, vocab_size=64)).items()}
    return {
        "plain": state,
        "visual_prefix": {f"visual.{k}": v for k, v in state.items()},
        "state_dict_module": {"state_dict": {f"module.visual.{k}": v for k, v in state.items()}, "epoch": 3},
        "weights_module_plain": {"weights": {f"module.{k}": v for k, v in state.items()}},
        "core_with_text_keys": {**{f"visual.{k}": v for k, v in state.items()}, **text},
    }


LAYOUTS = ["plain", "visual_prefix", "state_dict_module", "weights_module_plain", "core_with_text_keys"]


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("from_file", [False, True])
def test_vision_checkpoint_layouts_match_reference(layout, from_file, tmp_path):
    state = pe_vision_state(VISION)
    source = _layouts(state)[layout]
    if from_file:
        torch.save(source, tmp_path / "pe.pt")
        source = tmp_path / "pe.pt"
    model = pe.VisionTransformer(VISION).eval()
    report = pe.load_vision_checkpoint(model, source)
    assert sorted(report.loaded) == sorted(state) and report.unexpected == [] and report.resized == {}
    if layout == "core_with_text_keys":
        assert "token_embedding.weight" in report.ignored and "logit_scale" in report.ignored
    x = images()
    with torch.no_grad():
        out = model(x)
    assert out.shape == (2, 1 + VISION.num_patches, VISION.width)
    assert rel_err(out, reference_vision(state, x, VISION)) <= TOL


def test_vision_positional_embedding_is_resized_from_another_grid():
    state = pe_vision_state(VISION, grid=5)  # a 5x5 checkpoint table into the 8x8 model
    model = pe.VisionTransformer(VISION).eval()
    report = pe.load_vision_checkpoint(model, state)
    assert report.resized == {"positional_embedding": ((26, VISION.width), (65, VISION.width))}
    expected = bilinear_rows(state["positional_embedding"].double().numpy(), 8, 8)
    assert rel_err(model.positional_embedding.detach(), expected) <= TOL
    torch.testing.assert_close(model.positional_embedding[0], state["positional_embedding"][0], rtol=0, atol=0)


def test_vision_forward_at_another_input_size_matches_reference():
    state = pe_vision_state(VISION)
    model = pe.VisionTransformer(VISION).eval()
    pe.load_vision_checkpoint(model, state)
    x = images(batch=1, size=96)  # 6x6 grid: table resized and RoPE recomputed at run time
    with torch.no_grad():
        out = model(x)
    assert out.shape == (1, 37, VISION.width)
    assert rel_err(out, reference_vision(state, x, VISION)) <= TOL


def test_vision_unexpected_keys_are_reported():
    state = pe_vision_state(VISION)
    extra = {"ln_post.weight": torch.ones(VISION.width), "proj": torch.zeros(VISION.width, 8)}  # PE-Core's head
    source = {f"visual.{k}": v for k, v in {**state, **extra}.items()}
    report = pe.load_vision_checkpoint(pe.VisionTransformer(VISION), source)
    assert report.unexpected == ["ln_post.weight", "proj"]
    assert "unexpected keys ['ln_post.weight', 'proj']" in str(report)


def test_vision_missing_and_mismatched_keys_raise_and_leave_model_untouched():
    model = pe.VisionTransformer(VISION)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    state = pe_vision_state(VISION)
    del state["transformer.resblocks.1.mlp.c_fc.bias"]
    state["conv1.weight"] = torch.zeros(VISION.width, 3, 8, 8)
    with pytest.raises(pe.CheckpointError) as info:
        pe.load_vision_checkpoint(model, state)
    message = str(info.value)
    assert "missing keys ['transformer.resblocks.1.mlp.c_fc.bias']" in message
    assert "conv1.weight: got shape [128, 3, 8, 8], expected [128, 3, 16, 16]" in message
    for key, value in model.state_dict().items():
        assert torch.equal(value, before[key]), key

    state = pe_vision_state(VISION)
    state["positional_embedding"] = torch.zeros(1 + 64, VISION.width + 1)
    with pytest.raises(pe.CheckpointError, match=r"positional_embedding: got shape \[65, 129\], expected \[65, 128\]"):
        pe.load_vision_checkpoint(model, state)
    with pytest.raises(pe.CheckpointError, match="missing keys"):
        pe.load_vision_checkpoint(model, {f"visual.{k}": v for k, v in pe_text_state(TEXT).items()})


class Payload:  # an arbitrary object: a weights-only load must refuse to rebuild it
    pass


def test_loader_refuses_pickled_objects_and_bad_sources(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"state_dict": pe_vision_state(VISION), "payload": Payload()}, path)
    with pytest.raises(pickle.UnpicklingError):
        pe.load_vision_checkpoint(pe.VisionTransformer(VISION), path)
    with pytest.raises(FileNotFoundError, match="no checkpoint file"):
        pe.load_vision_checkpoint(pe.VisionTransformer(VISION), tmp_path / "missing.pt")
    with pytest.raises(TypeError, match="source must be a checkpoint path or a state dict, got int"):
        pe.load_vision_checkpoint(pe.VisionTransformer(VISION), 3)
    with pytest.raises(TypeError, match="model must be a TextTransformer"):
        pe.load_text_checkpoint(pe.VisionTransformer(VISION), {})


def test_bad_inputs_and_configs_are_named():
    model = pe.VisionTransformer(VISION)
    expected = r"x must be \[b, 3, h, w\] with h and w multiples of 16, got \[2, 3, 100, 128\]"
    with pytest.raises(ValueError, match=expected):
        model(torch.zeros(2, 3, 100, 128))
    with pytest.raises(ValueError, match="x must be"):
        model(torch.zeros(3, 128, 128))
    with pytest.raises(ValueError, match="width must be a positive multiple of vision.heads"):
        pe.VisionTransformer(VisionConfig(image_size=64, width=96, heads=5, layers=1))
    with pytest.raises(ValueError, match="divisible by 4"):
        pe.VisionTransformer(VisionConfig(image_size=64, width=60, heads=2, layers=1))
    with pytest.raises(ValueError, match="multiple of patch_size"):
        pe.VisionTransformer(VisionConfig(image_size=100, width=64, heads=1, layers=1))
    text = pe.TextTransformer(TEXT)
    with pytest.raises(ValueError, match=r"ids must be int64 \[b, n\] with n <= 32, got torch.float32"):
        text(torch.zeros(1, 32))
    with pytest.raises(ValueError, match=r"ids must lie in \[0, 49408\), got values in \[0, 49408\]"):
        text(torch.tensor([[49406, 49408, 0]]))


def test_init_is_deterministic_and_small():
    torch.manual_seed(0)
    a = pe.VisionTransformer(VISION)
    torch.manual_seed(0)
    b = pe.VisionTransformer(VISION)
    torch.manual_seed(1)
    c = pe.VisionTransformer(VISION)
    for key, value in a.state_dict().items():
        assert torch.equal(value, b.state_dict()[key]), key
    assert not torch.equal(a.conv1.weight, c.conv1.weight)
    block = a.transformer.resblocks[0]
    assert abs(block.attn.in_proj_weight.std().item() * VISION.width**0.5 - 1) < 0.1
    assert torch.equal(block.ln_1.weight, torch.ones(VISION.width)) and not block.attn.in_proj_bias.any()
    torch.manual_seed(0)
    t1 = pe.TextTransformer(TEXT).state_dict()
    torch.manual_seed(0)
    t2 = pe.TextTransformer(TEXT).state_dict()
    assert all(torch.equal(v, t2[k]) for k, v in t1.items())


# --- text tower ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def text_state() -> dict[str, torch.Tensor]:
    return pe_text_state(TEXT)


@pytest.fixture(scope="module")
def text_model(text_state) -> pe.TextTransformer:
    model = pe.TextTransformer(TEXT).eval()
    # A PE-Core checkpoint: text keys at the root, beside the vision tower's `visual.*` keys.
    core = {**text_state, **{f"visual.{k}": v for k, v in pe_vision_state(VISION).items()}}
    report = pe.load_text_checkpoint(model, {"state_dict": {f"module.{k}": v for k, v in core.items()}})
    assert report.unexpected == [] and "logit_scale" in report.ignored and "visual.conv1.weight" in report.ignored
    assert sorted(report.loaded) == sorted(k for k in text_state if k != "logit_scale")
    return model


def test_text_tower_matches_reference(text_model, text_state):
    ids = example_ids()
    with torch.no_grad():
        tokens, pooled = text_model(ids)
    ref_tokens, ref_pooled = reference_text(text_state, ids, TEXT)
    assert tokens.shape == (3, TEXT.context_length, TEXT.width) and pooled.shape == (3, TEXT.output_dim)
    assert rel_err(tokens, ref_tokens) <= TOL
    assert rel_err(pooled, ref_pooled) <= TOL


def test_text_tower_is_causal_and_pools_at_the_end_token(text_model):
    ids = example_ids(batch=1)  # end token at position 4
    changed = ids.clone()
    changed[0, 6] = 1234  # after the end token
    with torch.no_grad():
        tokens, pooled = text_model(ids)
        tokens2, pooled2 = text_model(changed)
    torch.testing.assert_close(tokens[:, :6], tokens2[:, :6], rtol=0, atol=0)
    assert not torch.equal(tokens[:, 6], tokens2[:, 6])
    torch.testing.assert_close(pooled, pooled2, rtol=0, atol=0)
    torch.testing.assert_close(pooled, tokens[:, 4] @ text_model.text_projection, rtol=1e-6, atol=1e-6)


def test_text_tower_matches_open_clip(text_model, text_state):
    transformer = pytest.importorskip("open_clip.transformer")
    ref = transformer.TextTransformer(
        context_length=TEXT.context_length,
        vocab_size=TEXT.vocab_size,
        width=TEXT.width,
        heads=TEXT.heads,
        layers=TEXT.layers,
        output_dim=TEXT.output_dim,
        output_tokens=True,
    ).eval()
    ref.load_state_dict({k: v for k, v in text_state.items() if k != "logit_scale"}, strict=True)
    ids = example_ids()
    with torch.no_grad():
        ref_pooled, ref_tokens = ref(ids)
        tokens, pooled = text_model(ids)
    assert rel_err(tokens, ref_tokens) <= TOL
    assert rel_err(pooled, ref_pooled) <= TOL


def test_text_loader_raises_on_shape_mismatch(text_state):
    bad = dict(text_state)
    bad["text_projection"] = torch.zeros(TEXT.width, TEXT.output_dim + 1)
    with pytest.raises(pe.CheckpointError, match=r"text_projection: got shape \[64, 33\], expected \[64, 32\]"):
        pe.load_text_checkpoint(pe.TextTransformer(TEXT), bad)


# --- ONNX export ---------------------------------------------------------------------------------------------


@pytest.mark.filterwarnings("ignore::torch.jit.TracerWarning", "ignore::DeprecationWarning")
@pytest.mark.parametrize("dynamo", [False, True])
def test_vision_onnx_export_matches_eager(dynamo, tmp_path):
    model = pe.VisionTransformer(VISION).eval()
    pe.load_vision_checkpoint(model, pe_vision_state(VISION))
    path = tmp_path / "vision.onnx"
    if dynamo:
        torch.onnx.export(
            model,
            (images(),),
            path,
            dynamo=True,
            external_data=False,
            input_names=["images"],
            output_names=["tokens"],
            dynamic_shapes={"x": {0: torch.export.Dim("b")}},
            verbose=False,
        )
    else:
        torch.onnx.export(
            model,
            (images(),),
            path,
            dynamo=False,
            opset_version=17,
            input_names=["images"],
            output_names=["tokens"],
            dynamic_axes={"images": {0: "b"}, "tokens": {0: "b"}},
        )
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for batch in (2, 3):
        x = images(batch=batch, seed=batch)
        with torch.no_grad():
            eager = model(x).numpy()
        (onnx_out,) = session.run(["tokens"], {"images": x.numpy()})
        assert onnx_out.shape == eager.shape
        assert rel_err(onnx_out, eager) <= TOL
