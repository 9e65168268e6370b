"""PETR-style 3D position code of the image tokens (REFERENCE.md section 4).

Dims legend: n batch of views (b * v), p tokens per view (gh * gw), k depth bins (D), c width.

Each token cell (row i, column j) sits at model-input pixel (u, v) = (j * stride, i * stride), as PETR places
it. Along its ray we take D linear-increasing depths d_k = d_0 + beta * k * (k + 1), beta = (d_max - d_0) /
(D (D + 1)), lift each to the camera frame (OpenCV axes: +z optical axis, +x right, +y down), move it into
the robot frame (+x forward, +y left, +z up, metres) with the camera-in-robot pose, normalise every axis into
[0, 1] by `petr_range`, take the inverse sigmoid, and map the 3 * D values per token through a per-token MLP
(PETR's 1x1 convs 3D -> 4C, ReLU, 4C -> C). The result is added to the keys of the decoder's
cross-attention only.
Reading: `petr_range` (+-10 m, z -2..3 m) and the depth limits (1..10 m) are not published; they fit indoor
following (config fields, REFERENCE.md section 4).
"""

from __future__ import annotations

import torch
from torch import nn

from uss_serve.model_config import USSConfig

_INVERSE_SIGMOID_EPS = 1e-5  # PETR's clamp; keeps points outside the range finite


def quaternion_to_rotation(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices [..., 3, 3] from quaternions [..., 4] (w, x, y, z); normalised here."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    w, x, y, z = q.unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z),
        2 * (x * y - w * z),
        2 * (x * z + w * y),
        2 * (x * y + w * z),
        1 - 2 * (x * x + z * z),
        2 * (y * z - w * x),
        2 * (x * z - w * y),
        2 * (y * z + w * x),
        1 - 2 * (x * x + y * y),
    ]
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


def inverse_sigmoid(x: torch.Tensor, eps: float = _INVERSE_SIGMOID_EPS) -> torch.Tensor:
    x = x.clamp(0, 1)
    return torch.log(x.clamp_min(eps) / (1 - x).clamp_min(eps))


class PETRCode(nn.Module):
    """(intrinsics [n, 4], poses [n, 7], geometry_valid bool [n]) -> key position code [n, p, c]."""

    def __init__(self, cfg: USSConfig):
        super().__init__()
        grid, stride, depth_bins = cfg.grid, cfg.vision.patch_size, cfg.depth_bins
        rows, cols = torch.meshgrid(torch.arange(grid), torch.arange(grid), indexing="ij")
        pixels = torch.stack([cols, rows], dim=-1).reshape(grid * grid, 2).float() * stride  # [p, 2] (u, v) px
        k = torch.arange(depth_bins, dtype=torch.float32)
        beta = (cfg.petr_depth_max - cfg.petr_depth_min) / (depth_bins * (depth_bins + 1))
        depths = cfg.petr_depth_min + beta * k * (k + 1)  # [k] metres
        lo = torch.tensor(cfg.petr_range[:3], dtype=torch.float32)
        hi = torch.tensor(cfg.petr_range[3:], dtype=torch.float32)
        self.register_buffer("pixels", pixels, persistent=False)
        self.register_buffer("depths", depths, persistent=False)
        self.register_buffer("range_lo", lo, persistent=False)
        self.register_buffer("range_size", hi - lo, persistent=False)
        # Stand-ins for rows without geometry: their code is zeroed anyway, but zero focal lengths or a zero
        # quaternion would put inf/NaN into the graph (and NaN * 0 is still NaN).
        self.register_buffer("safe_intrinsics", torch.tensor([1.0, 1.0, 0.0, 0.0]), persistent=False)
        self.register_buffer("safe_pose", torch.tensor([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]), persistent=False)
        self.mlp = nn.Sequential(nn.Linear(3 * depth_bins, 4 * cfg.dim), nn.ReLU(), nn.Linear(4 * cfg.dim, cfg.dim))

    def points(self, intrinsics: torch.Tensor, poses: torch.Tensor) -> torch.Tensor:
        """Robot-frame points [n, p, k, 3] in metres along every token's ray."""
        fx, fy, cx, cy = intrinsics.unbind(-1)  # each [n], model-input pixels
        ray_x = (self.pixels[:, 0] - cx[:, None]) / fx[:, None]  # [n, p]
        ray_y = (self.pixels[:, 1] - cy[:, None]) / fy[:, None]  # [n, p]
        rays = torch.stack([ray_x, ray_y, torch.ones_like(ray_x)], dim=-1)  # [n, p, 3], camera frame at z = 1
        rotation = quaternion_to_rotation(poses[:, 3:])  # [n, 3, 3], camera -> robot
        directions = rays @ rotation.transpose(1, 2)  # [n, p, 3], robot frame
        origin = poses[:, None, None, :3]  # [n, 1, 1, 3] camera position, metres
        return origin + self.depths[:, None] * directions[:, :, None, :]  # [n, p, k, 3]

    def forward(self, intrinsics: torch.Tensor, poses: torch.Tensor, geometry_valid: torch.Tensor) -> torch.Tensor:
        valid = geometry_valid[:, None]  # [n, 1]
        intrinsics = torch.where(valid, intrinsics, self.safe_intrinsics)
        poses = torch.where(valid, poses, self.safe_pose)
        n = intrinsics.shape[0]
        pts = (self.points(intrinsics, poses) - self.range_lo) / self.range_size  # [n, p, k, 3] in [0, 1]
        code = self.mlp(inverse_sigmoid(pts).reshape(n, self.pixels.shape[0], -1))  # [n, p, c]
        # Without calibration the decoder sees the original fused tokens (paper section 3.3).
        return torch.where(geometry_valid[:, None, None], code, torch.zeros_like(code))
