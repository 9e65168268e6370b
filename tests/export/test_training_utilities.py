"""Training utilities: freezing, param groups and learning rates, EMA update, memory bank, the window objective.

A config smaller than `tiny` (64 px, 2-block encoder, 64-wide planner) keeps every step well under a second.
"""

from __future__ import annotations

import math

import pytest
import torch
from small_model import SMALL_CONFIG
from uss_export.losses import presence_loss, waypoint_loss
from uss_export.model import USS
from uss_export.optimisation import apply_freezing, build_optimizer, cosine_schedule, param_groups, train_step
from uss_export.prompts import pad_prompt, roi_align_tokens
from uss_export.recipe import Objective, Optimiser
from uss_export.torch_memory_bank import TorchMemoryBank
from uss_export.window_objective import window_loss

from uss_serve import model_config as mc

SMALL = SMALL_CONFIG.replace(name="small", num_waypoints=4)
PAPER = Objective()  # the paper's three terms, world model included
OPTIMISER = Optimiser()  # appendix B: one trainable encoder block, backbone at 0.1 x lr
LR = 3e-4
WINDOW = 3


def build(cfg: mc.USSConfig = SMALL, objective: Objective = PAPER, blocks: int = 1) -> USS:
    torch.manual_seed(0)
    model = USS(cfg, objective)
    apply_freezing(model, blocks)
    return model


def make_batch(cfg: mc.USSConfig, prompt_type: str = "box", b: int = 2, t: int = WINDOW) -> dict:
    """Two distinguishable samples: different scenes, a straight and a curving path, the target in other views."""
    g = torch.Generator().manual_seed(0)
    v, hw, m = cfg.views, cfg.image_size, cfg.num_waypoints
    scene = torch.rand(b, 1, v, 3, hw, hw, generator=g) * 2 - 1
    images = (scene + 0.1 * torch.randn(b, t, v, 3, hw, hw, generator=g)).clamp(-1, 1)
    s = 0.5 * torch.arange(1, m + 1, dtype=torch.float32)  # metres along the path
    paths = torch.stack([torch.stack([s, 0 * s], -1), torch.stack([0.7 * s, 0.5 * s], -1)])[:b]  # [b, m, 2]
    visibility = torch.zeros(b, t, v)
    visibility[0, :, 0] = 1
    visibility[1:, :, 1 % v] = 1
    geometry = mc.example_step_inputs(cfg, batch=b)
    text = mc.example_text_inputs(cfg, batch=b)
    return dict(
        images=images,
        waypoints=paths[:, None].expand(b, t, m, 2).contiguous(),
        visibility=visibility,
        intrinsics=torch.from_numpy(geometry["intrinsics"]),
        poses=torch.from_numpy(geometry["poses"]),
        geometry_valid=torch.ones(b, dtype=torch.bool),
        prompt_type=prompt_type,
        box=torch.tensor([[10.0, 10.0, 40.0, 50.0], [20.0, 5.0, 60.0, 60.0]])[:b],
        point=torch.tensor([[20.0, 30.0], [40.0, 40.0]])[:b],
        mask=(torch.rand(b, 1, hw, hw, generator=g) > 0.5).float(),
        token_ids=torch.from_numpy(text["token_ids"]),
        noun_index=torch.from_numpy(text["noun_index"]),
        noun_mask=torch.from_numpy(text["noun_mask"]),
    )


# --- freezing and param groups -----------------------------------------------------------------------------------


@pytest.mark.parametrize("blocks", [1, 2])
def test_freezing_keeps_only_the_last_vision_blocks_trainable(blocks: int) -> None:
    cfg = SMALL
    model = build(cfg, blocks=blocks)
    assert not any(p.requires_grad for p in model.text.parameters())
    assert not any(p.requires_grad for p in model.ema_pathway.parameters())
    layers = cfg.vision.layers
    for name, p in model.vision.named_parameters():
        index = int(name.split(".")[2]) if name.startswith("transformer.resblocks.") else -1
        assert p.requires_grad == (index >= layers - blocks), name
    for part in (model.representation, model.prompts, model.waypoint_head, model.world_model):
        assert all(p.requires_grad for p in part.parameters())
    with pytest.raises(ValueError, match="trainable_vision_blocks"):
        apply_freezing(USS(SMALL), 3)


def test_param_groups_split_backbone_lr_and_weight_decay() -> None:
    model = build()
    groups = {g["name"]: g for g in param_groups(model, LR, OPTIMISER)}
    assert set(groups) == {"backbone/decay", "backbone/no_decay", "planner/decay", "planner/no_decay"}
    for name, g in groups.items():
        assert g["lr"] == pytest.approx(LR * (OPTIMISER.backbone_lr_mult if name.startswith("backbone") else 1))
        assert g["weight_decay"] == (OPTIMISER.weight_decay if name.endswith("/decay") else 0.0)
    names = [n for g in groups.values() for n in g["param_names"]]
    trainable = [n for n, p in model.named_parameters() if p.requires_grad]
    assert sorted(names) == sorted(trainable)  # every trainable parameter exactly once, nothing frozen
    last = f"vision.transformer.resblocks.{SMALL.vision.layers - 1}"
    assert f"{last}.attn.in_proj_weight" in groups["backbone/decay"]["param_names"]
    assert f"{last}.ln_1.weight" in groups["backbone/no_decay"]["param_names"]
    planner_no_decay = set(groups["planner/no_decay"]["param_names"])
    for expected in (
        "representation.fusion.queries",
        "representation.memory.anchor_embed",
        "representation.decoder.presence_query",
        "prompts.box.grid_embed",
        "prompts.type_embed.text",
        "representation.proj.bias",
        "waypoint_head.norm.weight",
    ):
        assert expected in planner_no_decay, expected
    assert "representation.proj.weight" in groups["planner/decay"]["param_names"]
    assert all(p.ndim >= 2 for g in groups.values() if g["name"].endswith("/decay") for p in g["params"])


def test_cosine_schedule_with_warmup_keeps_the_backbone_ratio() -> None:
    model = build()
    optimizer = build_optimizer(model, LR, OPTIMISER)
    assert optimizer.defaults["betas"] == (0.9, 0.999) and optimizer.defaults["eps"] == 1e-8
    scheduler = cosine_schedule(optimizer, total_steps=10, warmup_steps=2)
    lrs = []
    for _ in range(12):
        by_name = {g["name"]: g["lr"] for g in optimizer.param_groups}
        assert by_name["backbone/decay"] == pytest.approx(OPTIMISER.backbone_lr_mult * by_name["planner/decay"])
        lrs.append(by_name["planner/decay"] / LR)
        optimizer.step()
        scheduler.step()
    # warm-up reaches 1 on its last step; the cosine starts at 1 and reaches 0 at total_steps
    want = [0.5, 1.0] + [0.5 * (1 + math.cos(math.pi * k / 8)) for k in range(8)] + [0.0, 0.0]
    assert lrs == pytest.approx(want, abs=1e-9)
    with pytest.raises(ValueError, match="warmup_steps"):
        cosine_schedule(optimizer, total_steps=5, warmup_steps=5)


# --- the memory bank ---------------------------------------------------------------------------------------------


def test_memory_bank_follows_the_ring_buffer_convention() -> None:
    cfg = SMALL.replace(memory_length=2)
    p, c, v = cfg.num_tokens, cfg.dim, cfg.views
    bank = TorchMemoryBank(cfg, batch=1, like=torch.zeros(1))
    memory, age, valid = bank.read()
    assert memory.shape == (1, v, 3, p, c) and not valid.any()
    frames = [torch.full((1, v, p, c), float(i)) for i in range(3)]
    for frame in frames:
        bank.push(frame)
    memory, age, valid = bank.read()
    # frame 2 overwrote slot 0 (age 1 = the previous push), frame 1 sits in slot 1 (age 2); no anchor yet
    assert memory[0, 0, 0, 0, 0] == 2.0 and memory[0, 0, 1, 0, 0] == 1.0
    assert age.tolist() == [[1.0, 2.0, 0.0]] and valid.tolist() == [[True, True, False]]
    anchor = torch.full((1, v, p, c), 7.0, requires_grad=True)
    bank.set_anchor(anchor)
    bank.push(frames[0])
    memory, age, valid = bank.read()
    assert valid.tolist() == [[True, True, True]] and age.tolist() == [[2.0, 1.0, 1.0]]
    assert memory.requires_grad  # the anchor keeps its graph (phi learns through it); ring slots are detached
    zero = TorchMemoryBank(cfg.replace(memory_length=0), batch=2, like=torch.zeros(1))
    zero.push(frames[0].expand(2, -1, -1, -1))
    memory, age, valid = zero.read()
    assert memory.shape == (2, v, 1, p, c) and not valid.any()


# --- one step ----------------------------------------------------------------------------------------------------


def test_train_step_moves_trainable_weights_only_and_updates_the_ema_exactly() -> None:
    cfg = SMALL
    objective = Objective(ema_momentum=0.5)  # a large (1 - mu) makes the EMA move measurably in one step
    model = build(cfg, objective)
    optimizer = build_optimizer(model, LR, OPTIMISER)
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    logs = train_step(model, make_batch(cfg), optimizer)
    assert all(math.isfinite(logs[k]) for k in ("total", "waypoint", "presence", "world_model", "grad_norm"))
    assert logs["world_model"] > 0 and logs["lr"] == pytest.approx(LR)
    after = dict(model.named_parameters())
    for name, p in after.items():
        if name.startswith(("text.", "vision.")) and not p.requires_grad:
            assert torch.equal(p, before[name]), f"frozen {name} changed"
    moved = [n for n, p in after.items() if p.requires_grad and not torch.equal(p, before[n])]
    assert "vision.transformer.resblocks.1.mlp.c_fc.weight" in moved and "waypoint_head.out.weight" in moved
    mu = objective.ema_momentum
    for name, online in model.representation.named_parameters():
        ema_before, ema_after = before[f"ema_pathway.{name}"], after[f"ema_pathway.{name}"]
        want = mu * ema_before + (1 - mu) * online.detach()
        torch.testing.assert_close(ema_after, want, rtol=1e-6, atol=1e-8, msg=name)
    proj = "proj.weight"
    assert (after[f"ema_pathway.{proj}"] - before[f"ema_pathway.{proj}"]).abs().max() > 1e-5


@pytest.mark.parametrize("prompt_type", mc.PROMPT_TYPES)
def test_each_prompt_type_trains_its_own_encoder(prompt_type: str) -> None:
    model = build()
    terms = window_loss(model, make_batch(SMALL, prompt_type))
    terms.total.backward()
    encoder = {
        "text": model.prompts.text,
        "box": model.prompts.box,
        "point": model.prompts.point,
        "mask": model.prompts.mask,
    }
    for kind, module in encoder.items():
        got_grad = any(p.grad is not None and p.grad.abs().sum() > 0 for p in module.parameters())
        assert got_grad == (kind == prompt_type), kind
    assert all(p.grad is None for p in model.text.parameters())  # the frozen tower is not even traced


def test_world_model_target_comes_from_the_ema_pathway() -> None:
    model = build()
    batch = make_batch(SMALL)
    with torch.no_grad():
        base = window_loss(model, batch)
        for p in model.ema_pathway.decoder.parameters():
            p.add_(0.05 * torch.randn_like(p))
        moved = window_loss(model, batch)
    assert moved.waypoint.item() == pytest.approx(base.waypoint.item(), rel=1e-6)
    assert abs(moved.world_model.item() - base.world_model.item()) > 1e-4
    single = window_loss(model, make_batch(SMALL, t=1))  # no next frame in the window: no world-model term
    assert single.world_model.item() == 0.0
    plain = build(SMALL, Objective(lambda_wm=0.0))
    assert plain.world_model is None and plain.ema_pathway is None
    assert window_loss(plain, batch).world_model.item() == 0.0


def test_window_matches_stepping_the_model_like_the_server() -> None:
    """Context frames fill the memory, then each loss step equals a served step with the same ring buffer."""
    cfg, k, t = SMALL, 2, 4
    model = build(cfg).eval()
    batch = make_batch(cfg, "box", t=t)
    with torch.no_grad():
        terms = window_loss(model, dict(batch, context_frames=k))
        geometry = {n: batch[n] for n in ("intrinsics", "poses", "geometry_valid")}
        b, l = 2, cfg.prompt_length
        bank = TorchMemoryBank(cfg, b, like=torch.zeros(1))

        def serve(frame: int, prompt_tokens: torch.Tensor, prompt_mask: torch.Tensor):
            memory, age, valid = bank.read()
            return model.step(batch["images"][:, frame], prompt_tokens, prompt_mask, memory, age, valid, **geometry)

        # session start: the prompted view's frame tokens, RoIAlign, the prompt graph, as the server does
        first = serve(0, torch.zeros(b, l, cfg.dim), torch.zeros(b, l, dtype=torch.bool)).frame_tokens[:, 0]
        box_tokens = model.encode_spatial(
            roi_align_tokens(first, batch["box"], cfg.box_roi, cfg),
            torch.zeros(b, cfg.dim, cfg.point_roi, cfg.point_roi),
            torch.zeros(b, 1, cfg.image_size, cfg.image_size),
            first,
        )[0]
        prompt = pad_prompt(box_tokens, l)
        wp, pres = [], []
        for frame in range(t):
            out = serve(frame, *prompt)
            if frame >= k:
                wp.append(waypoint_loss(out.waypoints, batch["waypoints"][:, frame]))
                pres.append(presence_loss(out.presence_logits, batch["visibility"][:, frame]))
            bank.push(out.frame_tokens)
    assert terms.waypoint.item() == pytest.approx(torch.stack(wp).mean().item(), rel=1e-5)
    assert terms.presence.item() == pytest.approx(torch.stack(pres).mean().item(), rel=1e-5)
    # a context frame that is not the prompted one reaches the loss through the memory alone
    other = batch["images"].clone()
    other[:, 1] = -other[:, 1]
    with torch.no_grad():
        changed = window_loss(model, dict(batch, images=other, context_frames=k))
    assert abs(changed.waypoint.item() - terms.waypoint.item()) > 1e-5


def test_bad_batches_name_the_field() -> None:
    model = build()
    batch = make_batch(SMALL)
    with pytest.raises(ValueError, match="box: required"):
        window_loss(model, dict(batch, box=None))
    with pytest.raises(ValueError, match="waypoints: expected shape"):
        window_loss(model, dict(batch, waypoints=batch["waypoints"][:, :, :2]))
    with pytest.raises(ValueError, match="prompt_type"):
        window_loss(model, dict(batch, prompt_type="scribble"))
    with pytest.raises(ValueError, match="context_frames"):
        window_loss(model, dict(batch, context_frames=WINDOW))
    with pytest.raises(ValueError, match="prompt_view"):
        window_loss(model, dict(batch, prompt_view=torch.tensor([0, 5])))


def test_a_tiny_batch_overfits() -> None:
    model = build()
    optimizer = build_optimizer(model, LR, OPTIMISER)
    steps = 25
    scheduler = cosine_schedule(optimizer, total_steps=steps)
    batch = make_batch(SMALL)
    losses = [train_step(model, batch, optimizer, scheduler)["total"] for _ in range(steps)]
    assert losses[-1] < 0.5 * losses[0], losses
    assert sum(losses[-5:]) < sum(losses[:5]), losses


def test_attention_loss_steers_the_decoder_and_leaves_the_exported_attention_alone() -> None:
    cfg = SMALL
    model = build(cfg, Objective(lambda_attn=1.0))
    batch = make_batch(cfg)
    b, t, v = batch["images"].shape[:3]
    with pytest.raises(ValueError, match="target_tokens: required by the auxiliary attention loss"):
        window_loss(model, batch)
    cover = torch.zeros(b, t, v, cfg.num_tokens)
    cover[:, :, 0, :4] = 1.0  # the target fills view 0's first tokens in every sample
    terms = window_loss(model, dict(batch, target_tokens=cover))
    assert terms.attention.item() > 0 and terms.token.item() == 0.0
    terms.total.backward()
    first = model.representation.decoder.layers[0].cross_attn.attn
    assert first.q.weight.grad.abs().sum() > 0 and first.k.weight.grad.abs().sum() > 0
    attended = [layer.cross_attn.attn for layer in model.representation.decoder.layers]
    assert all(not a.keep_weights and a.weights is None for a in attended)  # switched off again, nothing kept
    # A few steps on this one loss move head 0's attention onto the target's tokens.
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(15):
        optimizer.zero_grad()
        term = window_loss(model, dict(batch, target_tokens=cover)).attention
        term.backward()
        optimizer.step()
        losses.append(term.item())
    assert losses[-1] < 0.5 * losses[0], losses
    # Explicit weights (training) and fused SDPA (what is exported) compute the same attention.
    x, kv = torch.randn(2, 3, cfg.dim), torch.randn(2, 5, cfg.dim)
    with torch.no_grad():
        fused = first(x, kv, kv)
        first.keep_weights = True
        explicit = first(x, kv, kv)
        first.keep_weights = False
    torch.testing.assert_close(explicit, fused, rtol=1e-5, atol=1e-6)
    assert first.weights.shape == (2, cfg.decoder_heads, 3, 5)


def test_position_loss_trains_a_head_on_the_view_states_that_is_not_exported() -> None:
    cfg = SMALL
    model = build(cfg, Objective(lambda_pos=1.0))
    assert model.target_position_head is not None
    assert not any(name.startswith("target_position_head") for name, _ in model.inference_named_parameters())
    batch = make_batch(cfg)
    b, t = batch["images"].shape[:2]
    with pytest.raises(ValueError, match="target_position: required"):
        window_loss(model, batch)
    where = torch.tensor([2.0, 0.5]).expand(b, t, 2)  # the target 2 m ahead, 0.5 m to the left
    terms = window_loss(model, dict(batch, target_position=where))
    assert terms.position.item() > 0
    terms.total.backward()
    assert model.target_position_head.weight.grad.abs().sum() > 0
    assert model.representation.decoder.layers[-1].cross_attn.attn.v.weight.grad.abs().sum() > 0  # S_t learns
    with pytest.raises(ValueError, match="target_position"):
        window_loss(model, dict(batch, target_position=where[..., :1]))
    assert build().target_position_head is None  # lambda_pos 0: nothing extra


def test_token_loss_trains_the_served_target_head() -> None:
    cfg = SMALL
    model = build(cfg, Objective(lambda_token=1.0))
    head = model.representation.target
    assert any(name.startswith("representation.target.") for name, _ in model.inference_named_parameters())
    batch = make_batch(cfg)
    b, t, v = batch["images"].shape[:3]
    with pytest.raises(ValueError, match="target_tokens: required"):
        window_loss(model, batch)
    cover = torch.zeros(b, t, v, cfg.num_tokens)
    cover[0, :, 0, :4] = 1.0  # the target fills sample 0's first tokens of view 0
    terms = window_loss(model, dict(batch, target_tokens=cover))
    assert terms.token.item() > 0
    terms.total.backward()
    assert head.logit.weight.grad.abs().sum() > 0
    assert model.representation.fusion.blocks[-1].write.norm_q.weight.grad.abs().sum() > 0  # Z_f learns from it
    with pytest.raises(ValueError, match="target_tokens"):
        window_loss(model, dict(batch, target_tokens=cover[..., :3]))
