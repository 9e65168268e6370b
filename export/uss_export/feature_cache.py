"""The frozen image encoder's output per episode frame, computed once and memory-mapped for training.

With the encoder frozen (`optimiser.trainable_vision_blocks` 0, as the default recipe trains), a training step's largest
cost is the encoder pass over every frame of its windows: 6 windows of 9 frames of 3 views is 162 images a
step, and the same frames come back in later steps. Their features never change, so each episode is encoded
once, on first use, and kept as a float32 .npy beside the frame cache; a step then reads 9 frames' features
(~1.3 MB) instead of running the tower. float32 and the encoder in eval mode: a step on cached features
computes what a step on the images computes (tests/export/test_feature_cache.py), only faster.

The file name carries a fingerprint of the encoder's weights and the input normalisation, so another encoder
(another --vision-checkpoint, a fine-tuned tower) never reads these features.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import warnings
from pathlib import Path

import numpy as np
import torch

from .data import EpisodeStore, normalised_images, save_cache_array
from .model import USS

_CHUNK_FRAMES = 16  # frames per encoder call (x views images): bounds the memory of encoding a long episode


def encoder_fingerprint(model: USS) -> str:
    """sha256 (16 hex digits) of the image encoder's weights, its config and the input normalisation."""
    digest = hashlib.sha256()
    cfg = model.cfg
    tower = dataclasses.asdict(cfg.vision)
    digest.update(json.dumps([tower, cfg.image_mean, cfg.image_std], sort_keys=True).encode())
    for name, tensor in sorted(model.vision.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().to("cpu", torch.float32).contiguous().numpy().tobytes())
    return digest.hexdigest()[:16]


class EncoderFeatureCache:
    """`frames(episode, idx)` -> the frozen encoder's output for those frames, f32 [t, v, p, W]."""

    def __init__(self, model: USS, store: EpisodeStore, device: torch.device | str = "cpu"):
        trains = [name for name, p in model.vision.named_parameters() if p.requires_grad]
        if trains:
            raise ValueError(
                f"feature cache: the image encoder trains ({len(trains)} tensors, e.g. {trains[0]}); "
                "cached features would go stale (keep it frozen, `--set optimiser.trainable_vision_blocks=0`, "
                "or train without the cache)"
            )
        self.model, self.store, self.device = model, store, torch.device(device)
        self.fingerprint = encoder_fingerprint(model)
        self._ort = _OrtEncoder(model) if self.device.type == "cpu" else None
        self._features: dict[int, np.ndarray] = {}
        self.encoded = 0  # episodes encoded by this instance (the rest were read from disk)

    def path(self, episode: int) -> Path:
        return self.store.cache_dir / f"{self.store.stamp(episode)}.features-{self.fingerprint}.npy"

    def frames(self, episode: int, idx: list[int]) -> torch.Tensor:
        if episode not in self._features:
            path = self.path(episode)
            if not path.is_file():
                self._encode(episode, path)
            self._features[episode] = np.load(path, mmap_mode="r")
        return torch.from_numpy(np.ascontiguousarray(self._features[episode][idx]))

    @torch.no_grad()
    def _encode(self, episode: int, path: Path) -> None:
        frames = self.store.episode(episode)["frames"]  # [t, v, h, w, 3] uint8
        cfg, vision = self.model.cfg, self.model.vision
        was_training = vision.training
        vision.eval()
        try:
            parts = []
            for start in range(0, frames.shape[0], _CHUNK_FRAMES):
                images = normalised_images(np.array(frames[start : start + _CHUNK_FRAMES]), cfg)  # [t', v, 3, h, w]
                if self._ort is not None:
                    out = self._ort(images.numpy())  # [t' * v, p, W]
                else:
                    out = self.model.image_features(images.to(self.device)).to("cpu", torch.float32).numpy()
                parts.append(out.reshape(images.shape[0], cfg.views, *out.shape[1:]))
        finally:
            vision.train(was_training)
        save_cache_array(path, np.concatenate(parts))
        self.encoded += 1


class _ImageFeatures(torch.nn.Module):
    def __init__(self, model: USS):
        super().__init__()
        self.model = model

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.model.image_features(images)


class _OrtEncoder:
    """The frozen encoder exported to ONNX once and run by ONNX Runtime, as the served graph runs it: on a CPU
    its convolutions run several times faster than torch's (the MobileNetV2 trunk at 128 px: about 7 ms against
    27-57 ms per image on two cores), and the features are the ones the server's encoder computes."""

    def __init__(self, model: USS):
        import onnxruntime as ort

        cfg = model.cfg
        example = torch.zeros(1, cfg.views, 3, cfg.image_size, cfg.image_size)
        buffer = io.BytesIO()
        with warnings.catch_warnings():  # the tracer's notes on shape checks that hold for these shapes
            warnings.simplefilter("ignore")
            torch.onnx.export(
                _ImageFeatures(model).eval(),
                (example,),
                buffer,
                input_names=["images"],
                output_names=["features"],
                dynamic_axes={"images": {0: "b"}, "features": {0: "n"}},
                opset_version=17,
                dynamo=False,
            )
        options = ort.SessionOptions()
        options.intra_op_num_threads = torch.get_num_threads()
        options.log_severity_level = 3
        self.session = ort.InferenceSession(buffer.getvalue(), options, providers=["CPUExecutionProvider"])

    def __call__(self, images: np.ndarray) -> np.ndarray:
        """images f32 [b, v, 3, h, w] (normalised) -> features f32 [b * v, p, W]."""
        return self.session.run(["features"], {"images": np.ascontiguousarray(images, np.float32)})[0]
