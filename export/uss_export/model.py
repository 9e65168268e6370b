"""USS: the unified spatial-semantic tracker, composed from its parts, and its three ONNX export wrappers.

Dims legend (as uss_serve/model_config.py): b batch, v views, n = b * v views stepped together, s memory
slots (anchor last), p tokens per view, W vision tower width, c planner width, l prompt tokens,
q abstraction queries per view (K_q), m waypoints, h/w model input pixels.

One control step (paper section 3):
    V_t   = Linear(E_vis(I_t)[:, 1:])                      frame tokens [n, p, c] (what the memory stores)
    Z_t   = MemoryEncoder(V_t, memory)                      [n, p, c]
    Q, Z_f = PromptFusion(Z_t, Y)                           [n, q, c], [n, p, c]
    S^, v^ = ViewDecoder([Q; q_pres], Z_f + PETR on keys)   [n, q, c], [n]
    W^_t  = WaypointDecoder(concat_views S^)                [b, m, 2] metres, robot frame (+x fwd, +y left)
`Representation` is everything from the projection to S^: the pathway the world model's EMA target copies.
Reading: the EMA pathway starts at the projection and reads the online image encoder's features of frame
t+1, detached. The encoder is frozen but for its last block(s), so a second encoder copy would cost a ViT
pass per frame for almost no change in the target.
"""

from __future__ import annotations

import os
from typing import NamedTuple

import torch
from torch import nn

from uss_serve.model_config import VISION_KINDS, USSConfig, VisionConfig

from .fusion import PromptFusion
from .heads import TargetHead, ViewDecoder, WaypointDecoder
from .memory import MemoryEncoder
from .mobilenet import MobileNetV2Trunk, load_mobilenet_checkpoint
from .pe import LoadReport, TextTransformer, VisionTransformer, load_text_checkpoint, load_vision_checkpoint
from .petr import PETRCode
from .prompts import PromptEncoder
from .recipe import Objective
from .world_model import WorldModel, make_ema_copy

_INIT_STD = 0.02  # planner Linears and learned embeddings (ViT/BERT convention)


def check_input(name: str, x: torch.Tensor, shape: tuple[int | None, ...], dtype: torch.dtype | None = None) -> None:
    """Raise a ValueError naming `name` when x's shape (None = any size) or dtype is not the expected one."""
    if torch.jit.is_tracing():  # the exporter traces the contract's example inputs; traced sizes only warn here
        return
    want = "[" + ", ".join("b" if d is None else str(d) for d in shape) + "]"
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name}: expected a tensor {want}, got {type(x).__name__}")
    if x.dim() != len(shape) or any(d is not None and d != g for d, g in zip(shape, x.shape, strict=True)):
        raise ValueError(f"{name}: expected shape {want}, got {list(x.shape)}")
    if dtype is not None and x.dtype != dtype:
        raise ValueError(f"{name}: expected dtype {dtype}, got {x.dtype}")
    if dtype is None and not x.is_floating_point():
        raise ValueError(f"{name}: expected a floating-point tensor, got {x.dtype}")


def build_image_encoder(cfg: VisionConfig) -> nn.Module:
    """The image encoder `cfg.kind` names: images [n, 3, h, w] -> tokens ([n, 1 + p, W] for a ViT, CLS first)."""
    if cfg.kind == "pe-vit":
        return VisionTransformer(cfg)
    if cfg.kind == "mobilenet-v2":
        return MobileNetV2Trunk(cfg)
    raise ValueError(f"vision.kind: expected one of {', '.join(VISION_KINDS)}, got {cfg.kind!r}")


class StepOutput(NamedTuple):
    waypoints: torch.Tensor  # [b, m, 2] metres, robot frame
    presence_logits: torch.Tensor  # [b, v]
    frame_tokens: torch.Tensor  # [b, v, p, c]
    target_logits: torch.Tensor  # [b, v, p], per token: is this the prompted target
    state: torch.Tensor  # [b, v * q, c], S_t (the world model's input)


class ViewOutput(NamedTuple):
    """What the representation pathway gives per view (n = b * v views)."""

    state: torch.Tensor  # [n, q, c], S^
    presence_logits: torch.Tensor  # [n]
    target_logits: torch.Tensor  # [n, p]


class Representation(nn.Module):
    """Projection, memory, fusion, PETR code, view decoder and target head, on views stacked into the batch
    (n = b * v)."""

    def __init__(self, cfg: USSConfig):
        super().__init__()
        self.proj = nn.Linear(cfg.vision.width, cfg.dim)
        self.memory = MemoryEncoder(cfg)
        self.fusion = PromptFusion(cfg)
        self.petr = PETRCode(cfg)
        self.decoder = ViewDecoder(cfg)
        self.target = TargetHead(cfg)

    def project(self, features: torch.Tensor) -> torch.Tensor:
        """Image-encoder tokens [n, p, W] -> frame tokens V [n, p, c]."""
        return self.proj(features)

    def forward(
        self,
        frame_tokens: torch.Tensor,
        prompt_tokens: torch.Tensor,
        prompt_mask: torch.Tensor,
        memory: torch.Tensor,
        memory_age: torch.Tensor,
        memory_valid: torch.Tensor,
        intrinsics: torch.Tensor,
        poses: torch.Tensor,
        geometry_valid: torch.Tensor,
    ) -> ViewOutput:
        """All inputs per view ([n, ...]) -> S^, presence logits and per-token target logits."""
        z = self.memory(frame_tokens, memory, memory_age, memory_valid)  # [n, p, c]
        queries, z_fused = self.fusion(z, prompt_tokens, prompt_mask)  # [n, q, c], [n, p, c]
        key_pos = self.petr(intrinsics, poses, geometry_valid).to(z_fused.dtype)  # [n, p, c]
        state, query_presence = self.decoder(queries, z_fused, key_pos)
        target_logits = self.target(z_fused)  # [n, p]
        presence = query_presence if query_presence is not None else self.target.presence(target_logits)
        return ViewOutput(state, presence, target_logits)


class USS(nn.Module):
    """The whole model. `inference_modules()` is what the exported graphs contain. The training objective
    decides which training-only parts exist beside them (none without one): the world model and its EMA
    pathway (lambda_wm > 0), the target-token head (lambda_token > 0) and the target-position head
    (lambda_pos > 0); none is ever exported."""

    def __init__(self, cfg: USSConfig, objective: Objective | None = None, planner_init: str = "trunc_normal"):
        super().__init__()
        if planner_init not in ("trunc_normal", "xavier"):
            raise ValueError(f"planner_init: expected 'trunc_normal' or 'xavier', got {planner_init!r}")
        self.cfg = cfg
        self.objective = objective or Objective(lambda_wm=0.0)
        self.vision = build_image_encoder(cfg.vision)  # initialises itself, or loads released weights
        self.text = TextTransformer(cfg.text)  # likewise, PE-Core; frozen in training
        self.representation = Representation(cfg)
        self.prompts = PromptEncoder(cfg)
        self.waypoint_head = WaypointDecoder(cfg)
        objective = self.objective
        self.world_model = WorldModel(cfg) if objective.world_model else None
        # The target's robot-frame (x, y) in metres read off S_t, for the auxiliary position loss.
        state_width = cfg.views * cfg.num_queries * cfg.dim
        self.target_position_head = nn.Linear(state_width, 2) if objective.lambda_pos > 0 else None
        self._init_planner_weights(planner_init)
        self.ema_pathway = make_ema_copy(self.representation) if objective.world_model else None

    # --- weights ------------------------------------------------------------------------------------------
    @torch.no_grad()
    def _init_planner_weights(self, scheme: str) -> None:
        """The one place planner weights are drawn (fixed order, so torch.manual_seed makes it reproducible).

        Linears: truncated normal std 0.02 (or Xavier uniform, `scheme` "xavier"), zero bias; convs (mask
        encoder): Kaiming normal, since a 1-channel 3x3 input has a fan-in of 9; LayerNorms: identity; learned
        queries and embeddings: normal std 0.02.
        The PE towers are left to pe.py's init and the released checkpoints.
        """
        planner = [self.representation, self.prompts, self.waypoint_head]
        planner += [m for m in (self.world_model, self.target_position_head) if m is not None]
        for part in planner:
            for module in part.modules():
                if isinstance(module, nn.Linear):
                    if scheme == "xavier":
                        nn.init.xavier_uniform_(module.weight)
                    else:
                        nn.init.trunc_normal_(module.weight, std=_INIT_STD, a=-2 * _INIT_STD, b=2 * _INIT_STD)
                    nn.init.zeros_(module.bias)
                elif isinstance(module, nn.Conv2d):
                    nn.init.kaiming_normal_(module.weight, nonlinearity="relu")
                    nn.init.zeros_(module.bias)
                elif isinstance(module, nn.LayerNorm):
                    nn.init.ones_(module.weight)
                    nn.init.zeros_(module.bias)
                else:  # learned embeddings and queries held directly by a module (ParameterDict included)
                    for param in module.parameters(recurse=False):
                        if param.dim() > 0:  # scalars (the target head's presence scale, shift) keep their own
                            nn.init.normal_(param, std=_INIT_STD)

    @torch.no_grad()
    def reset_ema(self) -> None:
        """Restart the EMA target from the online pathway (after loading pretrained or new weights)."""
        if self.ema_pathway is not None:
            self.ema_pathway.load_state_dict(self.representation.state_dict())

    def load_pretrained_vision(self, source: str | os.PathLike | dict) -> LoadReport:
        """Fill the image encoder from its released weights (path or state dict): a PE-Spatial checkpoint for a
        ViT, the ImageNet MobileNetV2 weights for a MobileNetV2 trunk."""
        if isinstance(self.vision, MobileNetV2Trunk):
            return load_mobilenet_checkpoint(self.vision, source)
        return load_vision_checkpoint(self.vision, source)

    def load_pretrained_text(self, source: str | os.PathLike | dict) -> LoadReport:
        """Fill the text tower from a PE-Core checkpoint (path or state dict)."""
        return load_text_checkpoint(self.text, source)

    def inference_modules(self) -> dict[str, nn.Module]:
        """The submodules the three export graphs are built from, by attribute name."""
        return {
            "vision": self.vision,
            "text": self.text,
            "representation": self.representation,
            "prompts": self.prompts,
            "waypoint_head": self.waypoint_head,
        }

    def inference_named_parameters(self):
        """(name, parameter) of every weight that is exported, named as in `self.named_parameters()`."""
        for prefix, module in self.inference_modules().items():
            for name, param in module.named_parameters():
                yield f"{prefix}.{name}", param

    def count_inference_parameters(self) -> int:
        return sum(p.numel() for _, p in self.inference_named_parameters())

    # --- forward pieces -------------------------------------------------------------------------------------
    def image_features(self, images: torch.Tensor) -> torch.Tensor:
        """images [b, v, 3, h, w] (normalised) -> image-encoder tokens [b * v, p, W] (a ViT's CLS dropped)."""
        hw = self.cfg.image_size
        check_input("images", images, (None, self.cfg.views, 3, hw, hw))
        tokens = self.vision(images.reshape(-1, 3, hw, hw))
        return tokens if isinstance(self.vision, MobileNetV2Trunk) else tokens[:, 1:]

    def sparse_state(
        self,
        pathway: Representation,
        frame_tokens: torch.Tensor,
        prompt_tokens: torch.Tensor,
        prompt_mask: torch.Tensor,
        memory: torch.Tensor,
        memory_age: torch.Tensor,
        memory_valid: torch.Tensor,
        intrinsics: torch.Tensor,
        poses: torch.Tensor,
        geometry_valid: torch.Tensor,
    ) -> ViewOutput:
        """Run `pathway` (online or EMA) per view: frame_tokens [b*v, p, c] and contract-shaped inputs ->
        S_t [b, v * q, c], presence logits [b, v] and target logits [b, v, p]."""
        cfg = self.cfg
        v, s, p, c, l = cfg.views, cfg.memory_slots, cfg.num_tokens, cfg.dim, cfg.prompt_length
        check_input("prompt_tokens", prompt_tokens, (None, l, c))
        check_input("prompt_mask", prompt_mask, (None, l), torch.bool)
        check_input("memory", memory, (None, v, s, p, c))
        check_input("memory_age", memory_age, (None, s))
        check_input("memory_valid", memory_valid, (None, s), torch.bool)
        check_input("intrinsics", intrinsics, (None, v, 4))
        check_input("poses", poses, (None, v, 7))
        check_input("geometry_valid", geometry_valid, (None,), torch.bool)

        def per_view(x: torch.Tensor) -> torch.Tensor:  # [b, ...] -> [b * v, ...], view index fastest
            return x[:, None].expand(-1, v, *x.shape[1:]).reshape(-1, *x.shape[1:])

        out = pathway(
            frame_tokens,
            per_view(prompt_tokens),  # [n, l, c]: every view reads the same prompt
            per_view(prompt_mask),  # [n, l]
            memory.reshape(-1, s, p, c),  # [n, s, p, c]
            per_view(memory_age),  # [n, s]
            per_view(memory_valid),  # [n, s]
            intrinsics.reshape(-1, 4),  # [n, 4]
            poses.reshape(-1, 7),  # [n, 7]
            per_view(geometry_valid),  # [n]
        )
        state = out.state.reshape(-1, v * cfg.num_queries, c)
        return ViewOutput(state, out.presence_logits.reshape(-1, v), out.target_logits.reshape(-1, v, p))

    def step(
        self,
        images: torch.Tensor,
        prompt_tokens: torch.Tensor,
        prompt_mask: torch.Tensor,
        memory: torch.Tensor,
        memory_age: torch.Tensor,
        memory_valid: torch.Tensor,
        intrinsics: torch.Tensor,
        poses: torch.Tensor,
        geometry_valid: torch.Tensor,
    ) -> StepOutput:
        """One control step on the step-graph inputs (model_config.STEP_INPUTS)."""
        cfg = self.cfg
        frame_tokens = self.representation.project(self.image_features(images))  # [n, p, c]
        state, presence, target = self.sparse_state(
            self.representation,
            frame_tokens,
            prompt_tokens,
            prompt_mask,
            memory,
            memory_age,
            memory_valid,
            intrinsics,
            poses,
            geometry_valid,
        )
        waypoints = self.waypoint_head(state)  # [b, m, 2]
        frame_tokens = frame_tokens.reshape(-1, cfg.views, cfg.num_tokens, cfg.dim)
        return StepOutput(waypoints, presence, frame_tokens, target, state)

    def encode_text(
        self, token_ids: torch.Tensor, noun_index: torch.Tensor, noun_mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """CLIP BPE ids [b, L] -> (prompt_tokens [b, l, c], prompt_mask [b, l])."""
        j = self.cfg.max_text_nouns
        check_input("token_ids", token_ids, (None, self.cfg.text.context_length), torch.int64)
        check_input("noun_index", noun_index, (None, j), torch.int64)
        check_input("noun_mask", noun_mask, (None, j), torch.bool)
        tokens, pooled = self.text(token_ids)  # [b, L, width], [b, output_dim]
        return self.prompts.encode_text(tokens, pooled, noun_index, noun_mask)

    def encode_spatial(
        self, box_roi: torch.Tensor, point_roi: torch.Tensor, mask: torch.Tensor, frame_tokens: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(box tokens [b, box_tokens, c], point tokens [b, point_tokens, c], mask anchor [b, p, c])."""
        cfg = self.cfg
        check_input("box_roi", box_roi, (None, cfg.dim, cfg.box_roi, cfg.box_roi))
        check_input("point_roi", point_roi, (None, cfg.dim, cfg.point_roi, cfg.point_roi))
        check_input("mask", mask, (None, 1, cfg.image_size, cfg.image_size))
        check_input("frame_tokens", frame_tokens, (None, cfg.num_tokens, cfg.dim))
        p = self.prompts
        return p.encode_box(box_roi), p.encode_point(point_roi), p.encode_mask(mask, frame_tokens)


# --- export wrappers: forward arguments = model_config *_INPUTS, outputs = *_OUTPUTS ----------------------------
# Each holds the model as `self.model`, so the exported initializers carry the model's own parameter names.


class StepGraph(nn.Module):
    def __init__(self, model: USS):
        super().__init__()
        self.model = model

    def forward(
        self,
        images: torch.Tensor,
        prompt_tokens: torch.Tensor,
        prompt_mask: torch.Tensor,
        memory: torch.Tensor,
        memory_age: torch.Tensor,
        memory_valid: torch.Tensor,
        intrinsics: torch.Tensor,
        poses: torch.Tensor,
        geometry_valid: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        out = self.model.step(
            images,
            prompt_tokens,
            prompt_mask,
            memory,
            memory_age,
            memory_valid,
            intrinsics,
            poses,
            geometry_valid,
        )
        return out.waypoints, out.presence_logits, out.frame_tokens, out.target_logits


class TextGraph(nn.Module):
    def __init__(self, model: USS):
        super().__init__()
        self.model = model

    def forward(
        self, token_ids: torch.Tensor, noun_index: torch.Tensor, noun_mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return self.model.encode_text(token_ids, noun_index, noun_mask)


class PromptGraph(nn.Module):
    def __init__(self, model: USS):
        super().__init__()
        self.model = model

    def forward(
        self, box_roi: torch.Tensor, point_roi: torch.Tensor, mask: torch.Tensor, frame_tokens: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.model.encode_spatial(box_roi, point_roi, mask, frame_tokens)
