"""Training utilities: freezing policy, AdamW param groups, cosine schedule, EMA update, one `train_step`.

Dims legend: b batch, t time steps of the window (T), v views, p tokens per view, c planner width,
l prompt tokens, s memory slots (anchor last), m waypoints, h/w model input pixels.

A training sample is a window of T consecutive frames with one prompt given on its first frame. The memory
is built inside the window exactly as the server's ring buffer builds it at run time (same layout, age 1 =
the previous frame, anchor in the last slot), from each step's frame tokens, detached: memory attention
then learns from the states it will meet at run time, and the backward pass stays one step deep.
Optimisation follows appendix B: AdamW (betas 0.9/0.999, eps 1e-8), lr 5e-5, weight decay 0.01 except on
norms, biases and embeddings, backbone at lr x 0.1, cosine schedule, gradient clipping at norm 35.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields

import torch
from torch import nn

from uss_serve.model_config import PROMPT_TYPES, USSConfig

from .layers import kept_attention_weights
from .losses import LossTerms, uss_loss
from .model import USS, check_input
from .prompts import pad_prompt, point_pseudo_box, roi_align_tokens
from .world_model import ema_update_

_BACKBONE_PREFIXES = ("vision.", "text.")  # the pretrained PE towers
_NO_DECAY_MARKERS = ("embed", "quer")  # learned tables and queries: class/positional embeddings, queries, ...


# --- the batch -------------------------------------------------------------------------------------------------


@dataclass
class WindowBatch:
    """T consecutive frames per sample and the prompt given on the first of them."""

    images: torch.Tensor | None  # [b, t, v, 3, h, w], normalised like the server's preprocessing; or None with
    # features: what the model's frozen image encoder makes of those images, [b, t, v, 1 + p, W]
    # (EncoderFeatureCache), so a step skips the encoder pass; only for a model whose encoder does not train.
    waypoints: torch.Tensor  # [b, t, m, 2] ground truth, metres, robot frame at each frame (+x fwd, +y left)
    visibility: torch.Tensor  # [b, t, v] target visible per view (bool or {0, 1})
    intrinsics: torch.Tensor  # [b, v, 4] (fx, fy, cx, cy) model-input pixels; the rig is fixed over the window
    poses: torch.Tensor  # [b, v, 7] camera-in-robot (x, y, z, qw, qx, qy, qz)
    geometry_valid: torch.Tensor  # [b] bool
    prompt_type: str  # one of model_config.PROMPT_TYPES, for the whole batch
    prompt_view: torch.Tensor | None = None  # [b] int64 view a spatial prompt was given on (default 0)
    box: torch.Tensor | None = None  # [b, 4] (x1, y1, x2, y2) model-input pixels, for "box"
    point: torch.Tensor | None = None  # [b, 2] (x, y) model-input pixels, for "point"
    mask: torch.Tensor | None = None  # [b, 1, h, w] binary, for "mask"
    token_ids: torch.Tensor | None = None  # [b, context] int64 CLIP BPE ids, for "text"
    noun_index: torch.Tensor | None = None  # [b, max_text_nouns] int64
    noun_mask: torch.Tensor | None = None  # [b, max_text_nouns] bool
    # The first `context_frames` frames only fill the memory (encoder and projection, no gradient, no loss), so
    # that a window can train with a full memory bank for the price of a few encoder passes.
    context_frames: int = 0
    # [b, t, v, p] share of each token's patch covered by the target (data.target_token_labels), for the
    # auxiliary token loss; required when the model has a target_token_head, ignored otherwise.
    target_tokens: torch.Tensor | None = None
    # [b, t, 2] the target's robot-frame (x, y) metres per frame (data.target_positions), for the auxiliary
    # position loss; required when the model has a target_position_head, ignored otherwise.
    target_position: torch.Tensor | None = None
    features: torch.Tensor | None = None
    # [b, t, 3] the velocity command executed before each frame (data.last_commands), the waypoint decoder's
    # extra input in a model with cfg.command_input; required there, ignored otherwise.
    last_command: torch.Tensor | None = None

    def to(self, device: torch.device | str) -> WindowBatch:
        """The same batch with every tensor on `device` (the sampler builds batches on the CPU)."""
        moved = {f.name: getattr(self, f.name) for f in fields(self)}
        return WindowBatch(**{k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in moved.items()})

    def validate(self, cfg: USSConfig) -> None:
        if (self.images is None) == (self.features is None):
            raise ValueError("images, features: expected exactly one of them (pixels, or the encoder's output)")
        hw = cfg.image_size
        name, pixels, per_frame = (
            ("images", self.images, (3, hw, hw))
            if self.images is not None
            else ("features", self.features, (1 + cfg.num_tokens, cfg.vision.width))
        )
        if pixels.dim() != 3 + len(per_frame):
            raise ValueError(f"{name}: expected [b, t, v, {', '.join(map(str, per_frame))}], got {list(pixels.shape)}")
        b, t, v = pixels.shape[:3]
        check_input(name, pixels, (b, t, cfg.views, *per_frame))
        check_input("waypoints", self.waypoints, (b, t, cfg.num_waypoints, 2))
        if self.visibility.shape != (b, t, v):
            raise ValueError(f"visibility: expected shape [{b}, {t}, {v}], got {list(self.visibility.shape)}")
        check_input("intrinsics", self.intrinsics, (b, v, 4))
        check_input("poses", self.poses, (b, v, 7))
        check_input("geometry_valid", self.geometry_valid, (b,), torch.bool)
        if not 0 <= self.context_frames < t:
            raise ValueError(
                f"context_frames: expected 0 <= context_frames < {t} (frames in the window), got {self.context_frames}"
            )
        if self.prompt_type not in PROMPT_TYPES:
            raise ValueError(f"prompt_type: expected one of {PROMPT_TYPES}, got {self.prompt_type!r}")
        if self.target_tokens is not None:
            check_input("target_tokens", self.target_tokens, (b, t, v, cfg.num_tokens))
        if self.target_position is not None:
            check_input("target_position", self.target_position, (b, t, 2))
        if self.last_command is not None:
            check_input("last_command", self.last_command, (b, t, 3))
        elif cfg.command_input:
            raise ValueError("last_command: required by a model that reads the previous command (command_input)")
        if self.prompt_view is not None:
            check_input("prompt_view", self.prompt_view, (b,), torch.int64)
            if bool(((self.prompt_view < 0) | (self.prompt_view >= v)).any()):
                raise ValueError(f"prompt_view: expected view indices in [0, {v}), got {self.prompt_view.tolist()}")
        needed = {
            "box": {"box": (b, 4)},
            "point": {"point": (b, 2)},
            "mask": {"mask": (b, 1, hw, hw)},
            "text": {
                "token_ids": (b, cfg.text.context_length),
                "noun_index": (b, cfg.max_text_nouns),
                "noun_mask": (b, cfg.max_text_nouns),
            },
        }[self.prompt_type]
        dtypes = {"token_ids": torch.int64, "noun_index": torch.int64, "noun_mask": torch.bool}
        for name, shape in needed.items():
            value = getattr(self, name)
            if value is None:
                raise ValueError(f"{name}: required for a {self.prompt_type!r} prompt, got None")
            check_input(name, value, shape, dtypes.get(name))


# --- the memory bank, torch twin of the Rust ring buffer ----------------------------------------------------------


class TorchMemoryBank:
    """Ring buffer [b, v, s, p, c] with the graph contract's layout: memory_length ring slots, anchor last.

    Slot k holds the frame pushed at `written[k]`; its age at read time is (frames pushed so far - written[k]),
    so the slot of the previous push has age 1. Empty slots are invalid with age 0. Every push writes a new
    storage tensor, so the memory an earlier step attended to stays intact for the backward pass.
    """

    def __init__(self, cfg: USSConfig, batch: int, like: torch.Tensor):
        self.length = cfg.memory_length
        shape = (batch, cfg.views, cfg.memory_length, cfg.num_tokens, cfg.dim)
        self.ring = like.new_zeros(shape)  # [b, v, L, p, c]
        self.anchor = like.new_zeros((batch, cfg.views, 1, cfg.num_tokens, cfg.dim))  # [b, v, 1, p, c]
        self.written = [-1] * (cfg.memory_length + 1)  # frame index per slot, -1 = empty; last = anchor
        self.frame = 0

    def set_anchor(self, anchor: torch.Tensor) -> None:
        """anchor [b, v, p, c] (a mask prompt's V_1 + phi(m_1)); keeps its graph, so phi learns through it."""
        self.anchor = anchor[:, :, None]
        self.written[-1] = self.frame

    def push(self, frame_tokens: torch.Tensor) -> None:
        """frame_tokens [b, v, p, c] of the step just taken, stored detached."""
        if self.length:
            slot = self.frame % self.length
            ring = self.ring.clone()
            ring[:, :, slot] = frame_tokens.detach()
            self.ring = ring
            self.written[slot] = self.frame
        self.frame += 1

    def read(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(memory [b, v, s, p, c], memory_age [b, s] frames, memory_valid bool [b, s])."""
        b = self.ring.shape[0]
        device = self.ring.device
        valid = torch.tensor([w >= 0 for w in self.written], device=device)
        age = torch.tensor([self.frame - w if w >= 0 else 0 for w in self.written], dtype=torch.float32, device=device)
        memory = torch.cat([self.ring, self.anchor], dim=2)  # [b, v, s, p, c]
        return memory, age.to(self.ring.dtype).expand(b, -1), valid.expand(b, -1)


# --- freezing, param groups, schedule, EMA -------------------------------------------------------------------------


def apply_freezing(model: USS) -> dict[str, int]:
    """Text tower frozen; image encoder frozen but for its last `vision.trainable_blocks` blocks (appendix B).

    Returns the trainable and frozen parameter counts (elements).
    """
    blocks = model.vision.transformer.resblocks
    keep = model.cfg.vision.trainable_blocks
    if not 0 <= keep <= len(blocks):
        raise ValueError(f"vision.trainable_blocks: expected 0..{len(blocks)}, got {keep}")
    model.text.requires_grad_(False)
    model.vision.requires_grad_(False)
    for block in blocks[len(blocks) - keep :]:
        block.requires_grad_(True)
    if model.ema_pathway is not None:
        model.ema_pathway.requires_grad_(False)
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    frozen = sum(p.numel() for p in model.parameters() if not p.requires_grad)
    return {"trainable": trainable, "frozen": frozen}


def param_groups(model: USS) -> list[dict]:
    """AdamW groups over the trainable parameters: (backbone | planner) x (decay | no decay).

    No weight decay on norms, biases (every parameter of fewer than 2 dims), embedding tables and learned
    queries. Each group carries "name" and "param_names" for logging and tests.
    """
    cfg = model.cfg
    groups: dict[tuple[bool, bool], dict] = {}
    for module_name, module in model.named_modules():
        for param_name, param in module.named_parameters(recurse=False):
            if not param.requires_grad:
                continue
            full = f"{module_name}.{param_name}" if module_name else param_name
            backbone = full.startswith(_BACKBONE_PREFIXES)
            no_decay = (
                param.ndim < 2
                or isinstance(module, (nn.LayerNorm, nn.Embedding))
                or any(marker in param_name for marker in _NO_DECAY_MARKERS)
            )
            key = (backbone, not no_decay)
            if key not in groups:
                groups[key] = {
                    "name": f"{'backbone' if backbone else 'planner'}/{'decay' if not no_decay else 'no_decay'}",
                    "params": [],
                    "param_names": [],
                    "lr": cfg.lr * (cfg.backbone_lr_mult if backbone else 1.0),
                    "weight_decay": cfg.weight_decay if not no_decay else 0.0,
                }
            groups[key]["params"].append(param)
            groups[key]["param_names"].append(full)
    return [groups[k] for k in sorted(groups)]


def build_optimizer(model: USS) -> torch.optim.AdamW:
    """AdamW over `param_groups(model)`; call `apply_freezing` first."""
    cfg = model.cfg
    return torch.optim.AdamW(
        param_groups(model), lr=cfg.lr, betas=(0.9, 0.999), eps=1e-8, weight_decay=cfg.weight_decay
    )


def cosine_schedule(
    optimizer: torch.optim.Optimizer, total_steps: int, warmup_steps: int = 0, min_lr_ratio: float = 0.0
) -> torch.optim.lr_scheduler.LambdaLR:
    """Linear warm-up over `warmup_steps`, then cosine decay to min_lr_ratio x lr at `total_steps`.

    The factor multiplies every group's own lr, so the backbone keeps its 0.1x ratio throughout.
    """
    if total_steps < 1:
        raise ValueError(f"total_steps: expected >= 1, got {total_steps}")
    if not 0 <= warmup_steps < total_steps:
        raise ValueError(f"warmup_steps: expected 0 <= warmup_steps < total_steps ({total_steps}), got {warmup_steps}")
    if not 0.0 <= min_lr_ratio <= 1.0:
        raise ValueError(f"min_lr_ratio: expected a value in [0, 1], got {min_lr_ratio}")

    def factor(step: int) -> float:
        if step < warmup_steps:
            return (step + 1) / warmup_steps
        progress = min(1.0, (step - warmup_steps) / max(1, total_steps - warmup_steps))
        return min_lr_ratio + (1.0 - min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def ema_update(model: USS) -> None:
    """theta_ema <- mu theta_ema + (1 - mu) theta for the EMA pathway (no-op without a world model)."""
    if model.ema_pathway is not None:
        ema_update_(model.ema_pathway, model.representation, model.cfg.ema_momentum)


# --- the window objective and one step -----------------------------------------------------------------------------


def encode_window_prompt(
    model: USS, batch: WindowBatch, first_tokens: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Prompt of the window from its first frame's tokens [b, v, p, c].

    Returns (prompt_tokens [b, l, c], prompt_mask [b, l], mask anchor [b, v, p, c] or None). The anchor is
    written into every view's anchor slot, as the server does (memory_valid is per slot, not per view).
    """
    cfg = model.cfg
    b, l = first_tokens.shape[0], cfg.prompt_length
    if batch.prompt_type == "text":
        with torch.no_grad():  # frozen text tower: no activations kept for backward
            tokens, pooled = model.text(batch.token_ids)
        prompt_tokens, prompt_mask = model.prompts.encode_text(tokens, pooled, batch.noun_index, batch.noun_mask)
        return prompt_tokens, prompt_mask, None
    view = batch.prompt_view if batch.prompt_view is not None else torch.zeros(b, dtype=torch.int64)
    prompted = first_tokens[torch.arange(b, device=first_tokens.device), view.to(first_tokens.device)]  # [b, p, c]
    if batch.prompt_type == "mask":
        anchor = model.prompts.encode_mask(batch.mask, prompted)  # [b, p, c]
        empty = prompted.new_zeros((b, l, cfg.dim)), torch.zeros(b, l, dtype=torch.bool, device=prompted.device)
        return *empty, anchor[:, None].expand(-1, cfg.views, -1, -1)
    if batch.prompt_type == "box":
        tokens = model.prompts.encode_box(roi_align_tokens(prompted, batch.box, cfg.box_roi, cfg))
    else:
        boxes = point_pseudo_box(batch.point, cfg.point_box_px)
        tokens = model.prompts.encode_point(roi_align_tokens(prompted, boxes, cfg.point_roi, cfg))
    prompt_tokens, prompt_mask = pad_prompt(tokens, l)
    return prompt_tokens, prompt_mask, None


def window_loss(model: USS, batch: WindowBatch | Mapping) -> LossTerms:
    """The paper's objective averaged over the loss steps of a window (frames context_frames .. T-1); the
    world-model term covers every loss step that has a next frame in the window."""
    if isinstance(batch, Mapping):
        batch = WindowBatch(**batch)
    cfg = model.cfg
    batch.validate(cfg)
    b, t_len, v = batch.waypoints.shape[0], batch.waypoints.shape[1], cfg.views
    k = batch.context_frames
    p, c = cfg.num_tokens, cfg.dim
    geometry = (batch.intrinsics, batch.poses, batch.geometry_valid)

    def encode(images: torch.Tensor) -> torch.Tensor:  # [b, t', v, 3, h, w] -> [b, t', v, 1+p, W]
        return model.image_features(images.flatten(0, 1)).unflatten(0, (b, images.shape[1], v))

    # The image encoder sees all frames of the window at once; everything after it is causal in time.
    if batch.features is not None:  # precomputed by the frozen encoder (EncoderFeatureCache)
        if any(param.requires_grad for param in model.vision.parameters()):
            raise ValueError(
                "features: precomputed encoder output given, but the image encoder trains "
                "(vision.trainable_blocks > 0); give images"
            )
        features = batch.features  # [b, t, v, 1+p, W]
    else:
        parts = []
        if k:
            with torch.no_grad():
                parts.append(encode(batch.images[:, :k]))
        parts.append(encode(batch.images[:, k:]))
        features = torch.cat(parts, dim=1)  # [b, t, v, 1+p, W]
    tokens = model.representation.project(features.flatten(0, 2)).reshape(b, t_len, v, p, c)  # [b, t, v, p, c]
    prompt_tokens, prompt_mask, anchor = encode_window_prompt(model, batch, tokens[:, 0])

    token_head = model.target_token_head
    if token_head is not None and batch.target_tokens is None:
        raise ValueError("target_tokens: required by the auxiliary token loss (lambda_token > 0), got None")
    if cfg.lambda_attn > 0 and batch.target_tokens is None:
        raise ValueError("target_tokens: required by the auxiliary attention loss (lambda_attn > 0), got None")
    position_head = model.target_position_head
    if position_head is not None and batch.target_position is None:
        raise ValueError("target_position: required by the auxiliary position loss (lambda_pos > 0), got None")
    attended = [layer.cross_attn.attn for layer in model.representation.decoder.layers] if cfg.lambda_attn > 0 else []
    bank = TorchMemoryBank(cfg, b, like=tokens)
    if anchor is not None:
        bank.set_anchor(anchor)
    states, presences, plans, memories, token_logits, attention, positions = [], [], [], [], [], [], []
    for t in range(t_len):
        if t < k:  # context: the memory stores projected frame tokens, which do not depend on the memory
            bank.push(tokens[:, t])
            continue
        memory = bank.read()
        with kept_attention_weights(attended):
            out = model.sparse_state(
                model.representation,
                tokens[:, t].reshape(b * v, p, c),
                prompt_tokens,
                prompt_mask,
                *memory,
                *geometry,
                return_fused=token_head is not None,
            )  # [b, v*q, c], [b, v] (, Z_f [b, v, p, c])
            if attended:  # head 0 of every decoder layer, the K_q query rows (not the presence query's)
                rows = [attn.weights[:, 0, : cfg.num_queries] for attn in attended]  # each [b*v, q, p]
                attention.append(torch.cat(rows, dim=1).reshape(b, v, -1, p))  # [b, v, layers*q, p]
        state, presence = out[:2]
        if token_head is not None:
            token_logits.append(token_head(out[2])[..., 0])  # [b, v, p]
        command = batch.last_command[:, t] if cfg.command_input else None  # [b, 3]
        plans.append(model.waypoint_head(state, command))  # [b, m, 2]
        if position_head is not None:
            positions.append(position_head(state.flatten(1)))  # [b, 2]
        states.append(state)
        presences.append(presence)
        memories.append(memory)
        bank.push(tokens[:, t])

    wm_pred = wm_target = None
    steps = t_len - k
    if model.world_model is not None and steps > 1:
        wm_pred = model.world_model(
            torch.stack(states[:-1], dim=1).flatten(0, 1), torch.stack(plans[:-1], dim=1).flatten(0, 1)
        )  # [b*(steps-1), v*q, c]
        with torch.no_grad():  # sg(.): the EMA target of loss step i is the EMA pathway on the next frame
            ema = model.ema_pathway
            ema_tokens = ema.project(features[:, k + 1 :].flatten(0, 2)).reshape(b, steps - 1, v * p, c)
            targets = [
                model.sparse_state(
                    ema, ema_tokens[:, i].reshape(b * v, p, c), prompt_tokens, prompt_mask, *memories[i + 1], *geometry
                )[0]
                for i in range(steps - 1)
            ]  # memories[i + 1]: the memory the online model saw at that next frame
        wm_target = torch.stack(targets, dim=1).flatten(0, 1)  # [b*(steps-1), v*q, c]

    return uss_loss(
        torch.stack(plans, dim=1).flatten(0, 1),  # [b*steps, m, 2]
        batch.waypoints[:, k:].flatten(0, 1),
        torch.stack(presences, dim=1).flatten(0, 1),  # [b*steps, v]
        batch.visibility[:, k:].flatten(0, 1),
        wm_pred,
        wm_target,
        cfg.lambda_pres,
        cfg.lambda_wm,
        cfg.smoothl1_beta,
        torch.stack(token_logits, dim=1) if token_logits else None,  # [b, steps, v, p]
        batch.target_tokens[:, k:] if (token_logits or attention) else None,
        cfg.lambda_token,
        torch.stack(attention, dim=1) if attention else None,  # [b, steps, v, layers*q, p]
        cfg.lambda_attn,
        torch.stack(positions, dim=1).flatten(0, 1) if positions else None,  # [b*steps, 2]
        batch.target_position[:, k:].flatten(0, 1) if positions else None,
        cfg.lambda_pos,
        cfg.control_waypoint_weight,
        cfg.presence_pos_weight,
    )


def train_step(
    model: USS,
    batch: WindowBatch | Mapping,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler | None = None,
) -> dict[str, float]:
    """One optimiser step on one window: loss, backward, clip, step, schedule, EMA. Returns floats to log."""
    model.train()
    optimizer.zero_grad(set_to_none=True)
    terms = window_loss(model, batch)
    terms.total.backward()
    params = [p for group in optimizer.param_groups for p in group["params"]]
    grad_norm = torch.nn.utils.clip_grad_norm_(params, model.cfg.grad_clip)
    lr = max(group["lr"] for group in optimizer.param_groups)  # the planner lr used by this step
    optimizer.step()
    if scheduler is not None:
        scheduler.step()
    ema_update(model)
    return {**terms.as_floats(), "grad_norm": float(grad_norm), "lr": lr}
