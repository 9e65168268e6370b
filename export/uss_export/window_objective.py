"""The objective of one training window, computed the way the server steps the model.

Dims legend: b batch, t time steps of the window (T), v views, p tokens per view, c planner width,
l prompt tokens, s memory slots (anchor last), m waypoints, h/w model input pixels.

A training sample is a window of T consecutive frames with one prompt given on its first frame. The memory
is built inside the window exactly as the server's ring buffer builds it at run time (same layout, age 1 =
the previous frame, anchor in the last slot), from each step's frame tokens, detached: memory attention
then learns from the states it will meet at run time, and the backward pass stays one step deep.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

from .batch import WindowBatch
from .layers import kept_attention_weights
from .losses import LossInputs, LossTerms, uss_loss
from .model import USS
from .prompts import pad_prompt, point_pseudo_box, roi_align_tokens
from .torch_memory_bank import TorchMemoryBank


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

    def encode(images: torch.Tensor) -> torch.Tensor:  # [b, t', v, 3, h, w] -> [b, t', v, p, W]
        return model.image_features(images.flatten(0, 1)).unflatten(0, (b, images.shape[1], v))

    # The image encoder sees all frames of the window at once; everything after it is causal in time.
    if batch.features is not None:  # precomputed by the frozen encoder (EncoderFeatureCache)
        if any(param.requires_grad for param in model.vision.parameters()):
            raise ValueError(
                "features: precomputed encoder output given, but the image encoder trains "
                "(trainable_vision_blocks > 0); give images"
            )
        features = batch.features  # [b, t, v, p, W]
    else:
        parts = []
        if k:
            with torch.no_grad():
                parts.append(encode(batch.images[:, :k]))
        parts.append(encode(batch.images[:, k:]))
        features = torch.cat(parts, dim=1)  # [b, t, v, p, W]
    tokens = model.representation.project(features.flatten(0, 2)).reshape(b, t_len, v, p, c)  # [b, t, v, p, c]
    prompt_tokens, prompt_mask, anchor = encode_window_prompt(model, batch, tokens[:, 0])

    objective = model.objective
    token_loss = objective.lambda_token > 0
    if token_loss and batch.target_tokens is None:
        raise ValueError("target_tokens: required by the token loss (lambda_token > 0), got None")
    if objective.lambda_attn > 0 and batch.target_tokens is None:
        raise ValueError("target_tokens: required by the auxiliary attention loss (lambda_attn > 0), got None")
    position_head = model.target_position_head
    if position_head is not None and batch.target_position is None:
        raise ValueError("target_position: required by the auxiliary position loss (lambda_pos > 0), got None")
    decoder_layers = model.representation.decoder.layers
    attended = [layer.cross_attn.attn for layer in decoder_layers] if objective.lambda_attn > 0 else []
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
            )  # S_t [b, v*q, c], presence [b, v], target logits [b, v, p]
            if attended:  # head 0 of every decoder layer, the K_q query rows (not the presence query's)
                rows = [attn.weights[:, 0, : cfg.num_queries] for attn in attended]  # each [b*v, q, p]
                attention.append(torch.cat(rows, dim=1).reshape(b, v, -1, p))  # [b, v, layers*q, p]
        state, presence = out.state, out.presence_logits
        if token_loss:
            token_logits.append(out.target_logits)  # [b, v, p]
        plans.append(model.waypoint_head(state))  # [b, m, 2]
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
                ).state
                for i in range(steps - 1)
            ]  # memories[i + 1]: the memory the online model saw at that next frame
        wm_target = torch.stack(targets, dim=1).flatten(0, 1)  # [b*(steps-1), v*q, c]

    inputs = LossInputs(
        waypoints=torch.stack(plans, dim=1).flatten(0, 1),  # [b*steps, m, 2]
        waypoints_target=batch.waypoints[:, k:].flatten(0, 1),
        presence_logits=torch.stack(presences, dim=1).flatten(0, 1),  # [b*steps, v]
        visible=batch.visibility[:, k:].flatten(0, 1),
        wm_pred=wm_pred,
        wm_target=wm_target,
        token_logits=torch.stack(token_logits, dim=1) if token_logits else None,  # [b, steps, v, p]
        token_cover=batch.target_tokens[:, k:] if (token_logits or attention) else None,
        attention_weights=torch.stack(attention, dim=1) if attention else None,  # [b, steps, v, layers*q, p]
        position=torch.stack(positions, dim=1).flatten(0, 1) if positions else None,  # [b*steps, 2]
        position_target=batch.target_position[:, k:].flatten(0, 1) if positions else None,
    )
    return uss_loss(inputs, model.objective)
