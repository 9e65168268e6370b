"""The memory bank in torch, for training: the Rust ring buffer's layout and age convention, differentiable.

Dims legend: b batch, v views, s memory slots (memory_length ring slots, anchor last), p tokens per view,
c planner width.
"""

from __future__ import annotations

import torch

from uss_serve.model_config import USSConfig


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
