"""USS model configurations and the graph contract shared by the exporter and the server.

This module is the one source of truth for shapes. It imports only numpy, so the server (which never
imports torch) and the exporter (which does) read the same definitions: the exporter builds the model
from a `USSConfig` and writes `config.to_dict()` into the ONNX metadata; the server rebuilds the config
from that metadata and uses `example_*_inputs` to warm up.

Dims legend used in every shape comment of the project:
  b batch (robot sessions stepped together), v camera views, s memory slots (memory_length + 1 anchor),
  p image tokens per view (grid_h * grid_w), c planner width C_v, l prompt tokens, m waypoints,
  h/w model input height/width in pixels.

Frames and units: waypoints are (x, y) in the robot frame at the time of the frame, +x forward, +y left,
metres. Camera poses are camera-in-robot (x, y, z metres, quaternion w, x, y, z; camera axes OpenCV-style:
+z optical axis, +x right, +y down). Intrinsics (fx, fy, cx, cy) are in model-input pixels.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from uss_client import protocol as P

# --- graph input/output names (the ONNX contract; see docs/ARCHITECTURE.md) ---------------------------

STEP_INPUTS = (
    "images",  # f32 [b, v, 3, h, w], normalised with image_mean/std
    "prompt_tokens",  # f32 [b, l, c], projected prompt tokens (zeros for a mask prompt)
    "prompt_mask",  # bool [b, l], True where prompt_tokens holds a real token
    "memory",  # f32 [b, v, s, p, c], memory bank storage as it lies; slot s-1 is the anchor
    "memory_age",  # f32 [b, s], frames since each slot was written
    "memory_valid",  # bool [b, s], False for empty slots (and the anchor slot unless a mask prompt set it)
    "intrinsics",  # f32 [b, v, 4], (fx, fy, cx, cy) in model-input pixels
    "poses",  # f32 [b, v, 7], camera-in-robot (x, y, z, qw, qx, qy, qz)
    "geometry_valid",  # bool [b], True when intrinsics and poses are real (enables the PETR 3D code)
)
STEP_OUTPUTS = (
    "waypoints",  # f32 [b, m, 2], robot frame, metres
    "presence_logits",  # f32 [b, v], one target-presence logit per view
    "frame_tokens",  # f32 [b, v, p, c], this frame's projected tokens, to push into the memory bank
    "target_logits",  # f32 [b, v, p], per token: is this the prompted target (rows then columns of the grid)
)
# Outputs a model exported before they existed may lack; the server serves it without them.
STEP_OUTPUTS_SINCE = {"target_logits": "exports with the target head"}
TEXT_INPUTS = (
    "token_ids",  # i64 [b, context_length], CLIP BPE ids, zero padded
    "noun_index",  # i64 [b, max_text_nouns], positions of the kept noun tokens in token_ids (0 = padding)
    "noun_mask",  # bool [b, max_text_nouns]
)
TEXT_OUTPUTS = (
    "prompt_tokens",  # f32 [b, l, c]: [pooled; nouns...; zero padding]
    "prompt_mask",  # bool [b, l]
)
PROMPT_INPUTS = (
    "box_roi",  # f32 [b, c, box_roi, box_roi], RoIAlign of frame_tokens over the box
    "point_roi",  # f32 [b, c, point_roi, point_roi], RoIAlign over the point's pseudo box
    "mask",  # f32 [b, 1, h, w], binary target mask resized to the model input
    "frame_tokens",  # f32 [b, p, c], projected tokens of the prompted view (for the mask anchor)
)
PROMPT_OUTPUTS = (
    "box_tokens",  # f32 [b, box_tokens, c]
    "point_tokens",  # f32 [b, point_tokens, c]
    "mask_anchor",  # f32 [b, p, c], V_1 + Flatten(phi(m_1)), stored in the memory's anchor slot
)
PROMPT_TYPES = P.PROMPT_TYPES  # the wire protocol owns the list
NUM_WAYPOINTS = 10  # M future waypoints of a plan (paper)
WAYPOINT_DT = 0.5  # seconds between consecutive waypoints, and the velocity rule's horizon (reading)


VISION_KINDS = ("pe-vit", "mobilenet-v2")


@dataclass(frozen=True)
class VisionConfig:
    """The image encoder: a PE-Spatial-style ViT (REFERENCE.md section 2), or an ImageNet MobileNetV2 trunk cut
    at stride 16 (`uss_export.mobilenet`; patch_size is then its stride, width its 96 channels, layers its 14
    blocks, and heads, mlp_ratio, ln_eps and rope_theta are unused)."""

    kind: str = "pe-vit"  # one of VISION_KINDS
    image_size: int = 512  # square model input, pixels
    patch_size: int = 16  # conv patchifier stride and kernel (no bias)
    width: int = 768  # token width of the encoder
    layers: int = 12
    heads: int = 12  # head dim = width / heads; must be divisible by 4 for 2D RoPE
    mlp_ratio: float = 4.0  # MLP hidden = width * mlp_ratio, exact GELU
    ln_eps: float = 1e-5
    rope_theta: float = 10000.0

    @property
    def grid(self) -> int:
        return self.image_size // self.patch_size

    @property
    def num_patches(self) -> int:
        return self.grid * self.grid


@dataclass(frozen=True)
class TextConfig:
    """PE-Core-style text tower (REFERENCE.md section 2). Frozen during training."""

    vocab_size: int = 49408  # CLIP BPE: 256 bytes + 256 '</w>' + 48,894 merges + start/end
    context_length: int = 32
    width: int = 1024
    layers: int = 24
    heads: int = 16
    mlp_ratio: float = 4.0
    output_dim: int = 1024  # text_projection columns
    ln_eps: float = 1e-5


@dataclass(frozen=True)
class USSConfig:
    """One USS model's shape: everything the exported graphs compute and the training-only world model's size.
    How a model is trained (objective, optimiser, schedule) is its recipe's (`uss_export.recipe`).
    `paper` carries every value of the paper's hyperparameter table."""

    name: str
    vision: VisionConfig
    text: TextConfig
    views: int = 3  # N camera views (3 in simulation, 1 on the real robot)
    dim: int = 256  # planner hidden width C_v (tokens projected vision.width -> dim)
    prompt_dim: int = 256  # prompt embedding width before the prompt MLP
    num_queries: int = 10  # K_q abstraction queries per view
    num_waypoints: int = NUM_WAYPOINTS
    waypoint_dt: float = WAYPOINT_DT
    memory_length: int = 16  # frames per view in the memory bank (0 disables memory)
    memory_layers: int = 2
    memory_heads: int = 8
    fusion_depth: int = 2  # read-write-read fusion blocks
    fusion_heads: int = 8
    decoder_layers: int = 2  # shared decoder over [queries; presence query] -> dense tokens
    decoder_heads: int = 8
    waypoint_layers: int = 1  # waypoint decoder: M learned queries cross-attending all views' states
    box_roi: int = 7  # RoIAlign output side for box prompts
    box_tokens: int = 9  # psi_box: adaptive pooling 7x7 -> 3x3, then MLP
    point_roi: int = 5
    point_tokens: int = 4  # psi_point: 5x5 -> 2x2
    point_box_px: float = 160.0  # side of the point's pseudo box, model-input pixels
    roi_sampling_ratio: int = 2  # RoIAlign samples per bin side (torchvision semantics)
    roi_aligned: bool = True
    max_text_nouns: int = 8  # noun tokens kept after the pooled token
    mask_channels: int = 16  # hidden width of the light mask encoder phi
    wm_layers: int = 2  # world model predictor F_phi
    wm_heads: int = 8
    wm_ffn: int = 1024
    depth_bins: int = 64  # PETR depth bins
    petr_depth_min: float = 1.0  # metres (PETR d_0)
    petr_depth_max: float = 10.0  # metres; indoor following
    # Where the PETR code goes: False = the keys of the decoder's cross-attention only (PETR's code,
    # REFERENCE.md section 4); True = added to the fused tokens themselves, keys and values (the paper's
    # wording, "add a 3D positional encoding to the fused visual tokens"), so an attended token brings its ray.
    petr_on_tokens: bool = False
    # Where a view's presence logit comes from: False = the view decoder's presence query (the paper's); True =
    # the most target-like token of the view (the target head's largest logit, scaled and shifted), so the
    # presence of every view is read off the same per-token evidence (docs/ARCHITECTURE.md, "Presence").
    presence_from_tokens: bool = False
    petr_range: tuple[float, float, float, float, float, float] = (-10.0, -10.0, -2.0, 10.0, 10.0, 3.0)
    image_mean: tuple[float, float, float] = (0.5, 0.5, 0.5)
    image_std: tuple[float, float, float] = (0.5, 0.5, 0.5)
    extra: dict[str, Any] = field(default_factory=dict, compare=False, hash=False)

    # --- derived shapes -------------------------------------------------------------------------------
    @property
    def grid(self) -> int:
        return self.vision.grid

    @property
    def num_tokens(self) -> int:
        """p: image tokens per view (CLS dropped)."""
        return self.vision.num_patches

    @property
    def memory_slots(self) -> int:
        """s: memory_length ring slots plus the persistent anchor slot (always last)."""
        return self.memory_length + 1

    @property
    def prompt_length(self) -> int:
        """l: the longest prompt-token sequence of any prompt type."""
        return max(1 + self.max_text_nouns, self.box_tokens, self.point_tokens)

    @property
    def image_size(self) -> int:
        return self.vision.image_size

    # --- serialisation ---------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> USSConfig:
        data = dict(data)
        vision = VisionConfig(**data.pop("vision"))
        text = TextConfig(**data.pop("text"))
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown USSConfig fields {sorted(unknown)}")
        for key in ("petr_range", "image_mean", "image_std"):
            if key in data:
                data[key] = tuple(data[key])
        return cls(vision=vision, text=text, **data)

    @classmethod
    def from_json(cls, text: str) -> USSConfig:
        return cls.from_dict(json.loads(text))

    def replace(self, **changes: Any) -> USSConfig:
        return dataclasses.replace(self, **changes)


_PAPER = USSConfig(name="paper", vision=VisionConfig(), text=TextConfig())

# Sized for >= 25 steps/s with 3 views on two CPU cores under ONNX Runtime, and CPU training. The paper's
# planner structure at a quarter of its width on a frozen ImageNet MobileNetV2 trunk (stride 16, 96 channels;
# `uss_export.mobilenet`); point box scaled with the input (160 px of 512 -> 40 px of 128).
_TINY = USSConfig(
    name="tiny",
    vision=VisionConfig(kind="mobilenet-v2", image_size=128, patch_size=16, width=96, layers=14, heads=1),
    text=TextConfig(width=64, layers=4, heads=4, output_dim=64),
    dim=128,
    prompt_dim=128,
    memory_heads=4,
    fusion_heads=4,
    decoder_heads=4,
    point_box_px=40.0,
    mask_channels=8,
    wm_heads=4,
    wm_ffn=256,
    depth_bins=16,
    # The shape choices of the trained default (docs/ARCHITECTURE.md, "Training at small scale"): a 4-frame
    # memory (0.4 s at 10 Hz), the PETR code on the fused tokens, the presence read off the target head's
    # tokens, and ImageNet's normalisation, as the trunk was trained.
    memory_length=4,
    petr_on_tokens=True,
    presence_from_tokens=True,
    image_mean=(0.485, 0.456, 0.406),
    image_std=(0.229, 0.224, 0.225),
)

CONFIGS: dict[str, USSConfig] = {c.name: c for c in (_PAPER, _TINY)}


def get_config(name: str) -> USSConfig:
    """Look a config up by name; a typo gets the nearest names suggested."""
    try:
        return CONFIGS[name]
    except KeyError:
        close = difflib.get_close_matches(name, CONFIGS, n=3)
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        raise KeyError(f"unknown config {name!r} (known: {', '.join(CONFIGS)}){hint}") from None


# --- example inputs: used by tests, the exporter (tracing) and the server's warm-up alike --------------


DEFAULT_HFOV = np.pi / 2  # radians: the rig's horizontal field of view (EVT-Bench's 90 degrees)
CAMERA_HEIGHT = 1.2  # metres above the floor, every camera of the rig


def pinhole_intrinsics(image_size: int, hfov_rad: float = DEFAULT_HFOV) -> np.ndarray:
    """(fx, fy, cx, cy) in pixels of a square pinhole image of side `image_size` and horizontal FOV `hfov_rad`."""
    f = (image_size / 2) / np.tan(hfov_rad / 2)
    return np.array([f, f, image_size / 2, image_size / 2], dtype=np.float32)


def default_intrinsics(cfg: USSConfig, hfov_rad: float = DEFAULT_HFOV) -> np.ndarray:
    """(fx, fy, cx, cy) in model-input pixels of the rig's cameras."""
    return pinhole_intrinsics(cfg.image_size, hfov_rad)


def default_poses(views: int) -> np.ndarray:
    """Camera-in-robot poses [v, 7] of the rig (the simulator's too): front, left (+90 deg yaw), right (-90 deg).

    Camera axes are OpenCV's (+z forward, +x right, +y down); the robot frame is +x forward, +y left, +z up.
    The rotation from camera to robot for the front camera maps z->x, x->-y, y->-z.
    """
    yaws = [0.0, np.pi / 2, -np.pi / 2][:views] if views <= 3 else np.linspace(0, 2 * np.pi, views, endpoint=False)
    out = []
    for yaw in yaws:
        r_front = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=np.float64)
        c, s = np.cos(yaw), np.sin(yaw)
        r_yaw = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        out.append([0.0, 0.0, CAMERA_HEIGHT, *_rotation_to_quaternion(r_yaw @ r_front)])
    return np.asarray(out, dtype=np.float32)


def _rotation_to_quaternion(r: np.ndarray) -> list[float]:
    """(w, x, y, z) of a proper rotation matrix (Shepperd's method, w >= 0)."""
    trace = np.trace(r)
    if trace > 0:
        s = np.sqrt(trace + 1.0) * 2
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = np.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k]) * 2
        q = [0.0, 0.0, 0.0, 0.0]
        q[0] = (r[k, j] - r[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (r[j, i] + r[i, j]) / s
        q[1 + k] = (r[k, i] + r[i, k]) / s
    q = np.asarray(q)
    q = q * (1 if q[0] >= 0 else -1)
    return (q / np.linalg.norm(q)).tolist()


def example_step_inputs(cfg: USSConfig, batch: int = 1, seed: int = 0, filled: int = 3) -> dict[str, np.ndarray]:
    """Inputs of the step graph with `filled` memory slots written and a 3-token prompt."""
    rng = np.random.default_rng(seed)
    b, v, s, p, c = batch, cfg.views, cfg.memory_slots, cfg.num_tokens, cfg.dim
    l, hw = cfg.prompt_length, cfg.image_size
    memory_valid = np.zeros((b, s), dtype=bool)
    memory_valid[:, : min(filled, cfg.memory_length)] = True
    prompt_mask = np.zeros((b, l), dtype=bool)
    prompt_mask[:, :3] = True
    return {
        "images": rng.uniform(-1, 1, (b, v, 3, hw, hw)).astype(np.float32),
        "prompt_tokens": (rng.standard_normal((b, l, c)) * prompt_mask[..., None]).astype(np.float32),
        "prompt_mask": prompt_mask,
        "memory": rng.standard_normal((b, v, s, p, c)).astype(np.float32),
        "memory_age": np.tile(np.arange(1, s + 1, dtype=np.float32), (b, 1)),
        "memory_valid": memory_valid,
        "intrinsics": np.tile(default_intrinsics(cfg), (b, v, 1)),
        "poses": np.tile(default_poses(v), (b, 1, 1)),
        "geometry_valid": np.ones((b,), dtype=bool),
    }


def example_text_inputs(cfg: USSConfig, batch: int = 1) -> dict[str, np.ndarray]:
    """Token ids of 'follow the person in the red shirt' shape-alike: [sot, 5 ids, eot, 0...]."""
    ids = np.zeros((batch, cfg.text.context_length), dtype=np.int64)
    ids[:, :7] = [49406, 1212, 518, 2533, 530, 518, 49407]
    noun_index = np.zeros((batch, cfg.max_text_nouns), dtype=np.int64)
    noun_index[:, :2] = [3, 5]
    noun_mask = noun_index > 0
    return {"token_ids": ids, "noun_index": noun_index, "noun_mask": noun_mask}


def example_prompt_inputs(cfg: USSConfig, batch: int = 1, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    hw = cfg.image_size
    mask = np.zeros((batch, 1, hw, hw), dtype=np.float32)
    mask[:, :, hw // 4 : hw // 2, hw // 3 : hw // 2] = 1.0
    return {
        "box_roi": rng.standard_normal((batch, cfg.dim, cfg.box_roi, cfg.box_roi)).astype(np.float32),
        "point_roi": rng.standard_normal((batch, cfg.dim, cfg.point_roi, cfg.point_roi)).astype(np.float32),
        "mask": mask,
        "frame_tokens": rng.standard_normal((batch, cfg.num_tokens, cfg.dim)).astype(np.float32),
    }
