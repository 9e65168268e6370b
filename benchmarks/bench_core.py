"""Benchmarks of uss_serve.core against the Python code it replaces, in one run on one thread.

    python benchmarks/bench_core.py [--repeats N] [--only resize jpeg roi_align bank]

Build the extension in release mode first (`pip install . --no-deps`, the maturin profile in pyproject).
Every contender runs on one thread (torch, OpenCV and the extension are pinned to 1), and the contenders
of one benchmark are timed in interleaved rounds so that load from other processes hits them alike.
Each benchmark first checks that its contenders agree, then prints median milliseconds and the speed-up
of uss_serve.core over each baseline, next to the speed-up it is meant to reach.
"""

from __future__ import annotations

import argparse
import collections
import io
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np
import simplejpeg
import torch
import torchvision
from PIL import Image

import uss_serve
from uss_serve import core

MEAN = np.array([0.5, 0.5, 0.5], np.float32)  # PE's normalisation (the paper's image_mean / image_std)
STD = np.array([0.5, 0.5, 0.5], np.float32)
SIZE = 512  # the paper's model input side, pixels


@dataclass
class Result:
    name: str
    ours_ms: float
    baselines_ms: dict[str, float]  # baseline name -> median ms
    targets: dict[str, float]  # baseline name -> speed-up it is meant to reach
    notes: list[str] = field(default_factory=list)

    def ratios(self) -> dict[str, float]:
        return {name: ms / self.ours_ms for name, ms in self.baselines_ms.items()}


def time_interleaved(contenders: dict[str, Callable[[], object]], repeats: int, warmup: int = 3) -> dict[str, float]:
    """Median wall time in ms of each contender, timed round-robin."""
    for fn in contenders.values():
        for _ in range(warmup):
            fn()
    samples: dict[str, list[float]] = {name: [] for name in contenders}
    for _ in range(repeats):
        for name, fn in contenders.items():
            start = time.perf_counter()
            fn()
            samples[name].append(time.perf_counter() - start)
    return {name: statistics.median(s) * 1e3 for name, s in samples.items()}


def camera_frame(h: int = 720, w: int = 1280, seed: int = 0) -> np.ndarray:
    """A camera-like RGB frame: smooth gradients, a few hard-edged objects and mild sensor noise."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    img = np.stack([x / w * 200 + 30, y / h * 180 + 40, 128 + 60 * np.sin(x / 90 + y / 140)], -1)
    for _ in range(12):
        y0, x0 = rng.integers(0, h - 80), rng.integers(0, w - 80)
        img[y0 : y0 + rng.integers(40, 200), x0 : x0 + rng.integers(40, 200)] = rng.uniform(0, 255, 3)
    img += rng.normal(0, 3, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def numpy_normalise(resized: np.ndarray) -> np.ndarray:
    """What a Python server does after the resize: /255, mean/std, HWC -> CHW (contiguous)."""
    x = resized.astype(np.float32) / 255.0
    return np.ascontiguousarray(((x - MEAN) / STD).transpose(2, 0, 1))


def pil_numpy(frame: np.ndarray) -> np.ndarray:
    return numpy_normalise(np.asarray(Image.fromarray(frame).resize((SIZE, SIZE), Image.BILINEAR)))


def opencv_numpy(frame: np.ndarray) -> np.ndarray:
    return numpy_normalise(cv2.resize(frame, (SIZE, SIZE), interpolation=cv2.INTER_LINEAR))


def bench_resize(repeats: int) -> Result:
    """1280x720 RGB -> normalised 3x512x512 float32."""
    frame = camera_frame()
    out = np.empty((1, 3, SIZE, SIZE), np.float32)
    level = 1 / 255 / 0.5 + 1e-5  # one level of 255 after normalisation
    assert np.abs(core.preprocess([frame], SIZE, MEAN, STD)[0] - pil_numpy(frame)).max() <= level
    assert np.abs(core.preprocess([frame], SIZE, MEAN, STD, antialias=False)[0] - opencv_numpy(frame)).max() <= level
    ms = time_interleaved(
        {
            "core (PIL-like, into out)": lambda: core.preprocess([frame], SIZE, MEAN, STD, out=out),
            "core (OpenCV-like, into out)": lambda: core.preprocess([frame], SIZE, MEAN, STD, out=out, antialias=False),
            "core (PIL-like, new array)": lambda: core.preprocess([frame], SIZE, MEAN, STD),
            "PIL + numpy": lambda: pil_numpy(frame),
            "OpenCV + numpy": lambda: opencv_numpy(frame),
        },
        repeats,
    )
    ours = ms["core (PIL-like, into out)"]
    return Result(
        "resize 1280x720 -> 3x512x512 f32",
        ours,
        {"PIL + numpy": ms["PIL + numpy"], "OpenCV + numpy": ms["OpenCV + numpy"]},
        {"PIL + numpy": 5.0, "OpenCV + numpy": 2.5},
        [
            f"core OpenCV-like mode {ms['core (OpenCV-like, into out)']:.2f} ms "
            f"({ms['OpenCV + numpy'] / ms['core (OpenCV-like, into out)']:.1f}x OpenCV + numpy, same filter)",
            f"core into a new array each call {ms['core (PIL-like, new array)']:.2f} ms",
        ],
    )


def bench_jpeg(repeats: int) -> Result:
    """A 1280x720 JPEG (quality 90, 4:2:0, camera-like content) -> normalised 3x512x512 float32."""
    jpeg = simplejpeg.encode_jpeg(camera_frame(), quality=90, colorsubsampling="420")
    out = np.empty((1, 3, SIZE, SIZE), np.float32)

    def baseline() -> np.ndarray:
        return pil_numpy(simplejpeg.decode_jpeg(jpeg))

    diff = np.abs(core.preprocess_jpeg([jpeg], SIZE, MEAN, STD)[0] - baseline())
    assert diff.mean() < 0.01 and diff.max() < 0.1, (diff.mean(), diff.max())  # decoders differ by a few levels
    ms = time_interleaved(
        {
            "core fused": lambda: core.preprocess_jpeg([jpeg], SIZE, MEAN, STD, out=out),
            "core decode only": lambda: core.decode_jpeg(jpeg),
            "simplejpeg decode only": lambda: simplejpeg.decode_jpeg(jpeg),
            "simplejpeg + PIL + numpy": baseline,
        },
        repeats,
    )
    return Result(
        "JPEG 1280x720 -> 3x512x512 f32",
        ms["core fused"],
        {"simplejpeg + PIL + numpy": ms["simplejpeg + PIL + numpy"]},
        {"simplejpeg + PIL + numpy": 2.0},
        [
            f"JPEG of {len(jpeg) / 1024:.0f} KiB (no DCT scale covers 512 px from 720 rows, so full size); "
            f"decode alone: core (zune-jpeg) {ms['core decode only']:.2f} ms, "
            f"simplejpeg (libjpeg-turbo) {ms['simplejpeg decode only']:.2f} ms",
        ],
    )


def pil_draft_numpy(jpeg: bytes, size: int) -> np.ndarray:
    """Pillow's scaled decode (libjpeg-turbo's reduced IDCT, Image.draft) at the smallest scale still covering
    `size`, then the antialiased resize and numpy normalisation."""
    image = Image.open(io.BytesIO(jpeg))
    image.draft("RGB", (size, size))
    return numpy_normalise(np.asarray(image.convert("RGB").resize((size, size), Image.BILINEAR)))


def bench_jpeg_views(repeats: int) -> Result:
    """Three 640x480 JPEG views (quality 85; 4:2:0 as the robot client encodes views twice the model input, 4:4:4
    as it encodes smaller ones) -> normalised 3x3x128x128 float32, the default model's input: the DCT-scaled fused
    path (1/2 here) against the full-size decode then resize (decode_jpeg per view, then preprocess) and against
    Pillow's draft decode then resize."""
    size = 128
    out = np.empty((3, 3, size, size), np.float32)
    views = {
        ss: [simplejpeg.encode_jpeg(camera_frame(480, 640, v), quality=85, colorsubsampling=ss) for v in range(3)]
        for ss in ("420", "444")
    }

    def contenders(jpegs: list[bytes]) -> dict[str, Callable[[], object]]:
        return {
            "scaled": lambda: core.preprocess_jpeg(jpegs, size, MEAN, STD, out=out),
            "full": lambda: core.preprocess([core.decode_jpeg(j) for j in jpegs], size, MEAN, STD, out=out),
            "pil": lambda: [pil_draft_numpy(j, size) for j in jpegs],
        }

    level = 1 / 255 / STD[0]  # one level of 255 after normalisation
    for jpegs in views.values():  # libjpeg-turbo's scaled decode and ours agree to a few levels
        diff = np.abs(
            core.preprocess_jpeg(jpegs, size, MEAN, STD) - np.stack([pil_draft_numpy(j, size) for j in jpegs])
        )
        assert diff.max() <= 3 * level + 1e-5 and diff.mean() <= 0.5 * level, (diff.max() / level, diff.mean() / level)
    timed = {f"{ss} {name}": fn for ss, jpegs in views.items() for name, fn in contenders(jpegs).items()}
    ms = time_interleaved(timed, repeats)
    kib = sum(len(j) for j in views["420"]) / 1024
    return Result(
        "3 JPEG views 640x480 4:2:0 -> 3x3x128x128 f32",
        ms["420 scaled"],
        {"full-size decode + resize": ms["420 full"], "Pillow draft + resize": ms["420 pil"]},
        {"full-size decode + resize": 3.0, "Pillow draft + resize": 1.0},
        [
            f"{kib:.0f} KiB for the three views; the goal is 2 ms for the three, here "
            f"{ms['420 scaled']:.2f} ms (scaled) against {ms['420 full']:.2f} ms (full size)",
            f"4:4:4 views: scaled {ms['444 scaled']:.2f} ms, full size {ms['444 full']:.2f} ms "
            f"({ms['444 full'] / ms['444 scaled']:.2f}x), Pillow draft {ms['444 pil']:.2f} ms "
            f"({ms['444 pil'] / ms['444 scaled']:.2f}x)",
        ],
    )


def bench_roi_align(repeats: int, boxes: int) -> Result:
    """RoIAlign over 768 x 32x32 tokens, 7x7 bins, sampling 2, aligned (the paper's box prompt)."""
    rng = np.random.default_rng(0)
    tokens = rng.standard_normal((32 * 32, 768)).astype(np.float32)  # [p, c] as the encoder emits them
    fmap = torch.from_numpy(np.ascontiguousarray(tokens.T).reshape(1, 768, 32, 32))  # torchvision's layout, given free
    corners = np.sort(rng.uniform(0, SIZE, (boxes, 2, 2)), axis=1).astype(np.float32)  # [k, (min, max), (x, y)]
    box = corners.reshape(boxes, 4)  # (x1, y1, x2, y2)
    rois = [torch.from_numpy(box)]

    def ours() -> np.ndarray:
        return core.roi_align(tokens, 32, box, 7, 1 / 16, 2, True)

    def theirs() -> torch.Tensor:
        return torchvision.ops.roi_align(fmap, rois, 7, 1 / 16, 2, True)

    np.testing.assert_array_equal(ours(), theirs().numpy())
    ms = time_interleaved({"core": ours, "torchvision": theirs}, repeats)
    return Result(
        f"RoIAlign {boxes} box{'es' if boxes > 1 else ''}, 768x32x32 -> 7x7",
        ms["core"],
        {"torchvision": ms["torchvision"]},
        {"torchvision": 5.0},
        ["bit-identical outputs; torchvision is handed the [1, c, h, w] map without counting the transpose"],
    )


def bench_bank(repeats: int) -> Result:
    """One step's memory traffic, 16 slots x 3 views x 1024 tokens x 256 channels f32 (50 MB window)."""
    views, length, tokens, channels = 3, 16, 1024, 256
    rng = np.random.default_rng(0)
    frames = [rng.standard_normal((views, tokens, channels)).astype(np.float32) for _ in range(4)]
    bank = core.MemoryBank(views, length, tokens, channels)
    window: collections.deque[np.ndarray] = collections.deque(maxlen=length)
    for i in range(length):
        bank.push(frames[i % 4])
        window.append(frames[i % 4])
    steps = {"ours": 0, "theirs": 0}  # each side walks the same frame sequence

    def ours():
        steps["ours"] += 1
        bank.push(frames[steps["ours"] % 4])
        return bank.storage(batched=True), bank.ages(batched=True), bank.valid(batched=True)

    def theirs():
        steps["theirs"] += 1
        window.append(frames[steps["theirs"] % 4])
        return np.stack(window, axis=1)[None]  # [1, v, s, p, c]: the window the graph reads, a 50 MB copy

    # Same frames in both: the ring holds the deque's frames (slot order differs by design: no reordering).
    memory, stacked = ours()[0][0], theirs()[0]
    assert sorted(memory[:, s].tobytes() for s in range(length)) == sorted(
        stacked[:, s].tobytes() for s in range(length)
    )
    ms = time_interleaved({"core push + window": ours, "numpy deque + np.stack": theirs}, repeats)
    return Result(
        "memory bank push + window 16x3x1024x256 f32",
        ms["core push + window"],
        {"numpy deque + np.stack": ms["numpy deque + np.stack"]},
        {"numpy deque + np.stack": 10.0},
        ["core copies one frame (3 MB) per step and hands the ring to the graph as it lies (zero-copy)"],
    )


BENCHMARKS: dict[str, Callable[[int], list[Result]]] = {
    "resize": lambda n: [bench_resize(n)],
    "jpeg": lambda n: [bench_jpeg(n), bench_jpeg_views(n)],
    "roi_align": lambda n: [bench_roi_align(n, 1), bench_roi_align(max(n // 4, 5), 32)],
    "bank": lambda n: [bench_bank(n)],
}


def pin_threads() -> None:
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    core.set_num_threads(1)


def report(result: Result) -> str:
    lines = [f"{result.name}: uss_serve.core {result.ours_ms:.3f} ms"]
    for name, ratio in result.ratios().items():
        target = result.targets[name]
        verdict = "meets" if ratio >= target else "MISSES"
        lines.append(
            f"    vs {name:<26} {result.baselines_ms[name]:8.3f} ms  -> {ratio:5.1f}x  ({verdict} target {target:g}x)"
        )
    lines += [f"    note: {note}" for note in result.notes]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=60, help="timed rounds per benchmark (median reported)")
    parser.add_argument("--only", nargs="+", choices=sorted(BENCHMARKS), help="run only these benchmarks")
    args = parser.parse_args(argv)
    pin_threads()
    print(
        f"uss_serve {uss_serve.__version__}, torch {torch.__version__}, torchvision {torchvision.__version__}, "
        f"OpenCV {cv2.__version__}, numpy {np.__version__}; 1 thread each; medians of {args.repeats} rounds"
    )
    for name in args.only or BENCHMARKS:
        for result in BENCHMARKS[name](args.repeats):
            print(report(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
