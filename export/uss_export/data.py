"""Simulator episodes (`uss-sim-data` .npz files, format in sim/README.md) as training windows for `window_loss`.

Dims legend: t frames of a window, v views, m waypoints, h/w model input pixels.

A window is what the server's session has seen at some step j of an episode, cut to what the loss needs:
    frames = [0] + [max(1, j - L) .. j - 1]  context (no grad: they only fill the memory bank)
           + [j .. j + n - 1]                 loss steps
with L = memory_length. The prompt is always drawn on frame 0, as at run time (the session's prompt is fixed
from its first frame). When j - L > 1, frame 0 is pushed first and then overwritten by the L frames that
follow it in the ring, so the bank at loss step j holds exactly frames j-L .. j-1 with ages L .. 1 — the
memory the server would hold at step j. (The mask anchor's slot carries a learned code, not its age, so the
jump from frame 0 to j - L changes nothing the model reads.)

Which window a training step gets is a pure function of (seed, step): a resumed run draws the same windows.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from uss_serve.model_config import PROMPT_TYPES, USSConfig
from uss_serve.tokenizer import ClipTokenizer

from .batch import WindowBatch

FORMAT_VERSION = 2  # uss_sim.dataset.FORMAT_VERSION; read here without importing the simulator (MuJoCo)
# The per-pixel arrays, decompressed once into the cache and memory-mapped (name suffix of each cache file).
_MAPPED = {"frames": "", "people": ".people"}
_EPISODE_KEYS = (
    "frames",
    "people",
    "waypoints",
    "visibility",
    "intrinsics",
    "poses",
    "prompt_view",
    "prompt_text",
    "prompt_box",
    "prompt_point",
    "prompt_mask",
    "robot_pose",
    "target_pose",
    "meta",
)


@dataclass(frozen=True)
class EpisodeRecord:
    """One episode file as listed by its split's index."""

    path: Path
    split: str
    seed: int
    steps: int  # observation steps t of the episode
    outcome: str


def read_index(root: str | os.PathLike, splits: tuple[str, ...] | None = None) -> list[EpisodeRecord]:
    """Episodes listed by the `index_<split>.json` files of `root` (all splits found, or only `splits`)."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"data: {root} is not a folder (expected the --out folder of uss-sim-data)")
    indexes = sorted(root.glob("index_*.json"))
    if not indexes:
        raise FileNotFoundError(f"data: no index_<split>.json in {root} (write the episodes with uss-sim-data)")
    records = []
    for index_path in indexes:
        index = json.loads(index_path.read_text())
        if index.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"{index_path}: format_version {index.get('format_version')!r}, expected {FORMAT_VERSION}")
        split = index["split"]
        if splits is not None and split not in splits:
            continue
        for row in index["episodes"]:
            records.append(
                EpisodeRecord(root / row["file"], split, int(row["seed"]), int(row["steps"]), str(row["outcome"]))
            )
    if splits is not None:
        missing = set(splits) - {r.split for r in records}
        if missing:
            found = sorted({r.split for r in records})
            raise ValueError(f"splits: {sorted(missing)} not found in {root} (found {found})")
    return records


def save_cache_array(path: Path, array: np.ndarray) -> None:
    """Write a cache .npy atomically: a killed run never leaves a short file, and runs sharing a cache folder
    write to their own temporary names."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp.npy")
    np.save(tmp, array)
    os.replace(tmp, path)


class EpisodeStore:
    """Random access to the episodes of one or more dataset folders.

    Frames are decompressed once per episode into an uncompressed .npy under `cache_dir` and memory-mapped
    from then on: a training step reads ~20 of an episode's ~250 frames, and inflating the whole compressed
    array for each window would cost about as much as the step itself. Everything else of an episode is small
    and kept in RAM.
    """

    def __init__(
        self, roots: list[str | os.PathLike], cache_dir: str | os.PathLike, splits: tuple[str, ...] | None = None
    ):
        if not roots:
            raise ValueError("roots: expected at least one dataset folder, got none")
        self.records: list[EpisodeRecord] = []
        for root in roots:
            self.records.extend(read_index(root, splits))
        self.cache_dir = Path(cache_dir)
        self._small: dict[int, dict] = {}
        self._mapped: dict[int, dict[str, np.ndarray]] = {}

    def __len__(self) -> int:
        return len(self.records)

    def episode(self, i: int) -> dict:
        """Arrays of episode i; "frames" [t, v, h, w, 3] and "people" [t, v, h, w] are read-only uint8 memmaps."""
        if i not in self._small:
            record = self.records[i]
            with np.load(record.path, allow_pickle=False) as data:
                missing = [k for k in _EPISODE_KEYS if k not in data.files]
                if missing:
                    version = json.loads(str(data["meta"])).get("format_version") if "meta" in data.files else None
                    raise ValueError(
                        f"{record.path}: missing {missing} (format_version {version!r}; this trainer reads "
                        f"{FORMAT_VERSION}: record the data again with uss-sim-data)"
                    )
                small = {k: data[k] for k in _EPISODE_KEYS if k not in _MAPPED}
                caches = {k: self.cache_dir / f"{self.stamp(i)}{_MAPPED[k]}.npy" for k in _MAPPED}
                for key, cache in caches.items():
                    if not cache.is_file():
                        save_cache_array(cache, data[key])
            small["meta"] = json.loads(str(small["meta"]))
            small["prompt_text"] = str(small["prompt_text"])
            if small["meta"].get("format_version") != FORMAT_VERSION:
                raise ValueError(
                    f"{record.path}: format_version {small['meta'].get('format_version')!r}, expected {FORMAT_VERSION}"
                )
            self._small[i] = small
            self._mapped[i] = {k: np.load(cache, mmap_mode="r") for k, cache in caches.items()}
        return {**self._small[i], **self._mapped[i]}

    def stamp(self, i: int) -> str:
        """Name of episode i's derived files in the cache: folder, split, seed and mtime, so a rewritten or
        relabelled episode file never reads another's cache."""
        record = self.records[i]
        return f"{record.path.parent.name}_{record.split}_{record.seed:06d}_{record.path.stat().st_mtime_ns}"

    def summary(self) -> dict:
        """What the store holds, for the checkpoint's meta: episodes and frames per split, seeds per split."""
        splits: dict[str, dict] = {}
        for r in self.records:
            s = splits.setdefault(r.split, {"episodes": 0, "frames": 0, "seeds": [r.seed, r.seed]})
            s["episodes"] += 1
            s["frames"] += r.steps
            s["seeds"] = [min(s["seeds"][0], r.seed), max(s["seeds"][1], r.seed)]
        return {"episodes": len(self.records), "frames": sum(r.steps for r in self.records), "splits": splits}


def window_frames(j: int, loss_steps: int, memory_length: int) -> tuple[list[int], int]:
    """Frame indices of the window ending in loss steps j .. j+n-1, and its number of context frames."""
    if j < 0 or loss_steps < 1 or memory_length < 0:
        raise ValueError(
            f"window_frames: expected j >= 0, loss_steps >= 1, memory_length >= 0; "
            f"got {j}, {loss_steps}, {memory_length}"
        )
    frames = [0, *range(max(1, j - memory_length), j + loss_steps)]  # frame 0 always: the prompt's frame
    return frames, len(frames) - loss_steps


class WindowSampler:
    """Draws training windows (`WindowBatch`) from an `EpisodeStore`, one prompt type per batch."""

    def __init__(
        self,
        store: EpisodeStore,
        cfg: USSConfig,
        loss_steps: int = 4,
        batch_size: int = 1,
        tokenizer: ClipTokenizer | None = None,
        folder_weights: list[float] | None = None,
        context_frames: int | None = None,
    ):
        """folder_weights: share of the draws given to each dataset folder (in the store's order), e.g. [1, 1]
        for half original data and half DAgger rollouts; None draws every window with equal probability.
        context_frames: at most this many memory-filling frames before the loss steps (besides the prompt
        frame); None = memory_length, the full bank. Fewer is cheaper: the loss steps then meet a partly
        filled bank, as the server's first steps of a session do, and later loss steps of the window still
        read the earlier ones from the memory.

        features: set (after construction, once the model's encoder is loaded) to an `EncoderFeatureCache` of
        the model's frozen image encoder, and windows carry its output ("features") instead of "images"."""
        if loss_steps < 1:
            raise ValueError(f"loss_steps: expected >= 1, got {loss_steps}")
        if context_frames is not None and context_frames < 0:
            raise ValueError(f"context_frames: expected >= 0 or None, got {context_frames}")
        self.context = cfg.memory_length if context_frames is None else min(context_frames, cfg.memory_length)
        if batch_size < 1:
            raise ValueError(f"batch_size: expected >= 1, got {batch_size}")
        self.store, self.cfg, self.loss_steps, self.batch_size = store, cfg, loss_steps, batch_size
        self.features = None  # an EncoderFeatureCache, see above
        self.tokenizer = tokenizer or ClipTokenizer(context_length=cfg.text.context_length)
        # Window end points: every j with j + n <= t, so each frame of an episode can be a loss step.
        starts = [max(0, r.steps - loss_steps + 1) for r in store.records]
        if sum(starts) == 0:
            raise ValueError(
                f"data: no episode has {loss_steps} frames (loss_steps); episodes hold "
                f"{[r.steps for r in store.records]} frames"
            )
        self._cumulative = np.cumsum(starts)  # [episodes]
        self._folders = None
        if folder_weights is not None:
            folders = list(dict.fromkeys(r.path.parent for r in store.records))  # in the store's order
            bad = any(not w >= 0 for w in folder_weights) or not sum(folder_weights)
            if len(folder_weights) != len(folders) or bad:
                raise ValueError(
                    f"folder_weights: expected {len(folders)} weights >= 0 (one per data folder, not "
                    f"all 0), got {folder_weights}"
                )
            # Per folder: its episodes' indices and the cumulative window counts within it.
            self._folders = []
            for folder in folders:
                idx = np.array([i for i, r in enumerate(store.records) if r.path.parent == folder])
                self._folders.append((idx, np.cumsum(np.asarray(starts)[idx])))
            self._folder_p = np.asarray(folder_weights, dtype=np.float64) / sum(folder_weights)

    @property
    def windows(self) -> int:
        """Distinct windows (one per loss-step start); windows * loss_steps ~ frames of the data."""
        return int(self._cumulative[-1])

    def sample(self, seed: int, step: int, prompt_type: str) -> WindowBatch:
        """The batch of training step `step` (same seed and step -> same windows)."""
        if prompt_type not in PROMPT_TYPES:
            raise ValueError(f"prompt_type: expected one of {PROMPT_TYPES}, got {prompt_type!r}")
        rng = np.random.default_rng([seed, step, 0x57E9])
        items = []
        if self._folders is None:
            for flat in rng.integers(0, self.windows, size=self.batch_size):
                i = int(np.searchsorted(self._cumulative, flat, side="right"))
                items.append(
                    self.window(i, self._batchable(i, int(flat - (self._cumulative[i - 1] if i else 0))), prompt_type)
                )
            return collate(items, prompt_type)
        for folder in rng.choice(len(self._folders), size=self.batch_size, p=self._folder_p):
            idx, cumulative = self._folders[folder]
            flat = rng.integers(0, cumulative[-1])
            k = int(np.searchsorted(cumulative, flat, side="right"))
            j = self._batchable(int(idx[k]), int(flat - (cumulative[k - 1] if k else 0)))
            items.append(self.window(int(idx[k]), j, prompt_type))
        return collate(items, prompt_type)

    def _batchable(self, episode: int, j: int) -> int:
        """In a batch of several windows, j = 0 (frame 0 a loss step, no context) becomes j = 1: every window
        then has frame 0 as context, so `collate` can align them by cutting context only."""
        if self.batch_size > 1 and j == 0 and self.store.records[episode].steps > self.loss_steps:
            return 1
        return j

    def window(self, episode: int, j: int, prompt_type: str) -> dict[str, torch.Tensor]:
        """One window of `episode` with loss steps j .. j+n-1, as unbatched tensors."""
        cfg = self.cfg
        ep = self.store.episode(episode)
        path = self.store.records[episode].path
        frames_idx, context = window_frames(j, self.loss_steps, self.context)
        t_all, v, fh, fw, _ = ep["frames"].shape
        if frames_idx[-1] >= t_all:
            raise ValueError(f"window: loss steps {j}..{j + self.loss_steps - 1} beyond the {t_all} frames of {path}")
        if v != cfg.views:
            raise ValueError(f"{path}: {v} views, the {cfg.name!r} config takes {cfg.views}")
        hw = cfg.image_size
        if (fh, fw) != (hw, hw):
            raise ValueError(
                f"{path}: frames are {fw}x{fh}, the model input is {hw}x{hw} (render the data with "
                f"uss-sim-data --image-size {hw})"
            )
        if self.features is not None:  # the frozen encoder's output for these frames, [t, v, p, W]
            pixels = {"features": self.features.frames(episode, frames_idx)}
        else:
            pixels = {"images": normalised_images(np.asarray(ep["frames"][frames_idx]), cfg)}  # [t, v, 3, h, w]
        out = {
            **pixels,
            "waypoints": torch.from_numpy(ep["waypoints"][frames_idx].astype(np.float32)),  # [t, m, 2] metres
            "visibility": torch.from_numpy(ep["visibility"][frames_idx].astype(bool)),  # [t, v]
            "intrinsics": torch.from_numpy(ep["intrinsics"].astype(np.float32)),  # [v, 4] pixels (frame = model)
            "poses": torch.from_numpy(ep["poses"].astype(np.float32)),  # [v, 7]
            "prompt_view": torch.tensor(int(ep["prompt_view"]), dtype=torch.int64),
            "target_tokens": torch.from_numpy(target_token_labels(ep, frames_idx, cfg)),  # [t, v, p]
            "target_position": torch.from_numpy(target_positions(ep, frames_idx)),  # [t, 2] metres, robot frame
            "context_frames": context,
        }
        if prompt_type == "text":
            prompt = self.tokenizer.prompt(ep["prompt_text"], cfg.max_text_nouns)
            out["token_ids"] = torch.from_numpy(np.array(prompt.token_ids, dtype=np.int64))
            out["noun_index"] = torch.from_numpy(np.array(prompt.noun_index, dtype=np.int64))
            out["noun_mask"] = torch.from_numpy(np.array(prompt.noun_mask, dtype=bool))
        elif prompt_type == "box":
            out["box"] = torch.from_numpy(ep["prompt_box"].astype(np.float32))  # [4] pixels of frame 0
        elif prompt_type == "point":
            out["point"] = torch.from_numpy(ep["prompt_point"].astype(np.float32))  # [2]
        else:
            out["mask"] = torch.from_numpy(model_mask(ep["prompt_mask"], hw))  # [1, h, w]
        return out


def normalised_images(frames: np.ndarray, cfg: USSConfig) -> torch.Tensor:
    """uint8 RGB [t, v, h, w, 3] -> f32 [t, v, 3, h, w], normalised like the server's preprocessing."""
    mean = torch.tensor(cfg.image_mean).view(1, 1, 3, 1, 1)
    std = torch.tensor(cfg.image_std).view(1, 1, 3, 1, 1)
    return (torch.from_numpy(frames).permute(0, 1, 4, 2, 3).float() / 255.0 - mean) / std


def target_positions(ep: dict, frames_idx: list[int]) -> np.ndarray:
    """The target's floor position in each frame's robot frame (+x forward, +y left, metres): f32 [t, 2].

    From the stored world poses; the label of the auxiliary position loss (docs/ARCHITECTURE.md).
    """
    robot = ep["robot_pose"][frames_idx].astype(np.float64)  # [t, 3] world (x, y, yaw)
    target = ep["target_pose"][frames_idx, None, :2].astype(np.float64)  # [t, 1, 2] world
    return world_to_robot_xy(robot, target)[:, 0].astype(np.float32)


def world_to_robot_xy(robot: np.ndarray, points: np.ndarray) -> np.ndarray:
    """World floor points [t, k, 2] -> each frame's robot frame (+x forward, +y left), metres, given the robot's
    world poses [t, 3] (x, y, yaw): the offset from the robot rotated by -yaw."""
    offset = points - robot[:, None, :2]  # [t, k, 2]
    c, s = np.cos(robot[:, 2])[:, None], np.sin(robot[:, 2])[:, None]
    return np.stack([c * offset[..., 0] + s * offset[..., 1], -s * offset[..., 0] + c * offset[..., 1]], -1)


def target_token_labels(ep: dict, frames_idx: list[int], cfg: USSConfig) -> np.ndarray:
    """Per frame and view, the share of each token's patch that shows the target: f32 [t, v, p].

    From the episode's person segmentation (`people`, 1 = the target's pixels), so occlusion and the target's
    silhouette are exact and a distractor's tokens are 0. Training-only labels for the token and attention
    losses (docs/ARCHITECTURE.md, "Training"). Rows then columns of the token grid, as the encoder emits them.
    """
    return token_cover(np.asarray(ep["people"][frames_idx]) == 1, cfg.grid)


def token_cover(mask: np.ndarray, grid: int) -> np.ndarray:
    """bool [..., h, w] -> f32 [..., grid * grid]: the share of each token's patch that the mask covers."""
    *lead, h, w = mask.shape
    if h % grid or w % grid:
        raise ValueError(f"mask: {w}x{h} pixels do not tile a {grid}x{grid} token grid")
    cells = mask.reshape(*lead, grid, h // grid, grid, w // grid).mean(axis=(-3, -1), dtype=np.float32)
    return cells.reshape(*lead, grid * grid)


def model_mask(mask: np.ndarray, size: int) -> np.ndarray:
    """bool [fh, fw] -> f32 [1, size, size] of {0, 1}, by the server's rule (area resize, then >= half)."""
    levels = np.where(mask, 255, 0).astype(np.uint8)
    resized = np.asarray(Image.fromarray(levels, mode="L").resize((size, size), Image.BILINEAR))
    return (resized >= 128).astype(np.float32)[None]


# Window keys with a time axis; a window has "images" or, from an encoder feature cache, "features".
_PER_FRAME = ("images", "features", "waypoints", "visibility", "target_tokens", "target_position")


def collate(items: list[dict], prompt_type: str) -> WindowBatch:
    """Stack unbatched windows into one batch (loss steps are equal; context may differ, see below)."""
    length = [x["waypoints"].shape[0] for x in items]  # frames of each window
    frames = min(length)
    if any(n != frames for n in length):
        if min(x["context_frames"] for x in items) == 0:
            raise ValueError(
                "collate: a window without context (frame 0 as a loss step) cannot share a batch with "
                "longer windows; draw j >= 1 for batches (WindowSampler does)"
            )
        # Windows near an episode's start are shorter. Cut the others' oldest context frames (never frame 0,
        # the prompt frame) so the batch is rectangular; those windows then see a shorter memory.
        cut = []
        for x, n in zip(items, length, strict=True):
            keep = [0, *range(n - frames + 1, n)]
            drop = n - frames
            cut.append(
                {
                    **{k: (v[keep] if k in _PER_FRAME else v) for k, v in x.items()},
                    "context_frames": x["context_frames"] - drop,
                }
            )
        items = cut
    stacked = {k: torch.stack([x[k] for x in items]) for k in items[0] if k != "context_frames"}
    stacked.setdefault("images", None)  # windows from an encoder feature cache carry "features" instead
    return WindowBatch(
        prompt_type=prompt_type,
        context_frames=items[0]["context_frames"],
        geometry_valid=torch.ones(len(items), dtype=torch.bool),
        **stacked,
    )
