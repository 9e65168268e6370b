"""Type stubs of `uss_serve._core`, the Rust hot path (crates `rust/uss_core`, binding `rust/uss_py`).

Dims: v views, s = length + 1 memory slots, p tokens per view, c channels, k boxes, m waypoints,
h/w model input height/width. Robot frame: +x forward, +y left, +yaw counter-clockwise; metres,
seconds, radians.

Errors: a bad argument raises ValueError (shape, size, value, undecodable JPEG) or TypeError (wrong
type or dtype) whose message starts with the argument's name and says what it got and what was
expected. A bug inside the extension raises RuntimeError; no Rust panic reaches Python.

Threads: every function releases the GIL around its real work, so a server's thread pool runs them
in parallel with each other and with ONNX Runtime. The extension itself uses `get_num_threads()`
worker threads (default 1: the calling thread only); see `set_num_threads`.
"""

from collections.abc import Sequence
from typing import Literal

import numpy as np
import numpy.typing as npt

__version__: str

_DType = Literal["float32", "float16"] | type[np.float32] | type[np.float16] | np.dtype

def set_num_threads(n: int) -> None:
    """Let the kernels use `n` threads (1..256). 1 (the default) runs all work on the calling thread.

    With n > 1, multi-view preprocessing spreads views, and roi_align spreads boxes, over a private pool
    of n threads (rayon's global pool is never used). Beside ONNX Runtime keep n + ORT's intra-op threads
    <= the core count. Raises ValueError for n outside 1..256.
    """

def get_num_threads() -> int:
    """The thread budget set by `set_num_threads` (default 1)."""

def preprocess(
    frames: Sequence[npt.NDArray[np.uint8]] | npt.NDArray[np.uint8],
    size: int | tuple[int, int],
    mean: Sequence[float],
    std: Sequence[float],
    *,
    out: npt.NDArray[np.float32] | npt.NDArray[np.float16] | None = None,
    dtype: _DType | None = None,
    antialias: bool = True,
) -> npt.NDArray[np.float32] | npt.NDArray[np.float16]:
    """Resize and normalise one frame per view into the model input [v, 3, h, w].

    frames: one uint8 RGB frame [H, W, 3] per view (a list or tuple, or a [v, H, W, 3] array); any
        size, each its own; any memory layout (crops, flipped or strided views are gathered first).
        A lone [H, W, 3] array is refused: wrap it in a list.
    size: model input side (square) or (height, width), pixels, each >= 1.
    mean, std: three floats each, per RGB channel on the [0, 1] scale; std > 0. The output is
        (x / 255 - mean) / std computed in float32, exactly as numpy computes it on the resized bytes.
    out: optional C-contiguous, writeable array [v, 3, h, w] to write into (no allocation per call);
        returned as is. Its dtype picks the output dtype unless `dtype` is given (they must agree).
    dtype: "float32" (default) or "float16" (rounded from the float32 value).
    antialias: True = PIL `Image.resize(size, BILINEAR)` (PE's training transform; a filter that widens
        with the downscale factor), to within 1 level before normalisation. False = OpenCV
        `INTER_LINEAR` (fixed 2x2 kernel, aliases when downscaling), to within 1 level.
    Returns `out`, or a new array [v, 3, h, w].
    """

def decode_jpeg(data: bytes) -> npt.NDArray[np.uint8]:
    """Decode one JPEG (baseline or progressive; RGB, grayscale or CMYK) to uint8 RGB [H, W, 3].

    data: the JPEG stream as `bytes` (wrap a bytearray or memoryview in bytes()). The decoder is
        zune-jpeg: within a few levels of libjpeg-turbo (different IDCT rounding and chroma upsampling).
    Raises ValueError naming `data` when the stream cannot be decoded, including a scan that ends before
    its last block (a truncated stream, or a frame header claiming more pixels than the data holds:
    refused before decoding when its scans are too short for the blocks claimed).
    """

def preprocess_jpeg(
    jpegs: Sequence[bytes],
    size: int | tuple[int, int],
    mean: Sequence[float],
    std: Sequence[float],
    *,
    out: npt.NDArray[np.float32] | npt.NDArray[np.float16] | None = None,
    dtype: _DType | None = None,
    antialias: bool = True,
) -> npt.NDArray[np.float32] | npt.NDArray[np.float16]:
    """`decode_jpeg` then `preprocess`, fused per view (the decoded frame never reaches Python).

    jpegs: one JPEG `bytes` per view. Other arguments and the result are as for `preprocess`. With
        antialias=True a view whose sides are at least 2, 4 or 8 times the model input's is decoded in the
        DCT domain at 1/2, 1/4 or 1/8 scale (the largest that still covers `size` on both axes, Pillow's
        `Image.draft` rule; sequential frames: baseline or extended, grayscale or three components with
        4:4:4, 4:2:2, 4:2:0 or 4:4:0 sampling), then resized as `preprocess` does: within 3 levels of
        Pillow's draft decode then resize for 4:4:4, 4:2:0 and grayscale. Otherwise, and for
        antialias=False, the output equals `preprocess([decode_jpeg(j) for j in jpegs], ...)` exactly.
    Raises ValueError naming `jpegs[i]` for an undecodable stream, as `decode_jpeg` does.
    """

def roi_align(
    tokens: npt.NDArray[np.float32],
    grid: int | tuple[int, int],
    boxes: npt.NDArray[np.float32] | npt.NDArray[np.float64],
    output_size: int | tuple[int, int],
    spatial_scale: float = 1.0,
    sampling_ratio: int = -1,
    aligned: bool = False,
) -> npt.NDArray[np.float32]:
    """RoIAlign over a token-major grid, bit-compatible with `torchvision.ops.roi_align` on CPU (float32).

    tokens: float32 [p, c], p = grid_h * grid_w tokens in row-major grid order, exactly as the encoder
        emits them (no transpose needed; any memory layout).
    grid: (grid_h, grid_w) of the token grid, or one int for a square grid.
    boxes: [k, 4] (x1, y1, x2, y2) in input-image pixels; float64 is rounded to float32 first. Boxes may
        lie partly or wholly outside the image, and may be zero-sized or inverted (as torchvision allows).
        Coordinates must be finite; a box needing more than 2**22 bilinear samples is refused.
    output_size: (ph, pw) bins, or one int; each in 1..1024.
    spatial_scale: grid cells per input pixel (1 / patch size, e.g. 1/16); finite and > 0.
    sampling_ratio: samples per bin side; <= 0 means adaptive, ceil(box side / bins) per box.
    aligned: True shifts box coordinates by -0.5 cell (pixel-centre alignment), as in torchvision.
    Returns float32 [k, c, ph, pw], equal to
    `torchvision.ops.roi_align(tokens.T.reshape(1, c, gh, gw), [boxes], output_size, spatial_scale,
    sampling_ratio, aligned)` up to the last bit.
    """

def waypoints_to_velocity(
    waypoints: npt.NDArray[np.float32] | npt.NDArray[np.float64],
    horizon_s: float,
    *,
    max_forward: float,
    max_backward: float,
    max_lateral: float,
    max_yaw_rate: float,
    previous: tuple[float, float, float] | None = None,
    dt: float | None = None,
    max_linear_accel: float | None = None,
    max_yaw_accel: float | None = None,
) -> tuple[float, float, float]:
    """The paper's velocity rule: (v_x m/s, v_y m/s, yaw rate rad/s) from predicted waypoints.

    (v_x, v_y) = first waypoint / horizon_s; yaw rate = atan2(y, x) of the final waypoint / horizon_s
    (0 when the final waypoint is within 1e-6 m of the origin). Then each axis is clamped to its limit,
    and, when `previous` and an acceleration limit are given, the change from `previous` is capped.

    waypoints: [m, 2] (x, y), m >= 1, metres, robot frame (+x forward, +y left); all finite.
    horizon_s: the fixed horizon, seconds, finite and > 0.
    max_forward: bound on +v_x, m/s. max_backward: bound on -v_x, m/s (0 = never reverse).
    max_lateral: bound on |v_y|, m/s. max_yaw_rate: bound on |yaw rate|, rad/s.
        Each limit is >= 0; float("inf") disables it.
    previous: the last command sent (v_x, v_y, yaw rate), finite; None for the first command of a
        session (nothing to ramp from).
    dt: seconds since `previous` was sent, finite and > 0; required when `previous` and an
        acceleration limit are both given.
    max_linear_accel: bound on |(Δv_x, Δv_y)| / dt, m/s² (the change is scaled down as a vector).
    max_yaw_accel: bound on |Δ yaw rate| / dt, rad/s².
    The result always respects the speed limits, even if `previous` did not.
    """

class MemoryBank:
    """A per-session ring buffer of frame tokens plus a persistent anchor slot, for the step graph.

    Storage is [v, s, p, c] with s = length + 1: ring slots 0..length-1, the anchor (mask prompt) in
    slot s - 1, exactly the step graph's `memory` input without its batch axis. A push overwrites the
    oldest ring slot in place; attention over memory is order-free given each slot's age, so the storage
    is handed to ONNX Runtime as it lies, with no reordering copy.

    Age convention (`ages()`, frames, float32 [s]), read at the time of a step before that step's push:
    a ring slot written by the latest push has age 1, the one before it age 2, and so on (push number n
    of N pushes so far has age N - n + 1). The anchor has age 1 + the pushes since `set_anchor`, so
    calling `set_anchor` right after pushing the prompted frame gives the anchor that frame's age.
    Unwritten slots have age 0 and are invalid; the anchor is valid from `set_anchor` until
    `clear_anchor` or `reset`. Length 0 is allowed: only the anchor slot exists.

    Thread safety: every method may be called from any thread; push, set_anchor and reset take an
    internal lock with the GIL released. `storage()` is a live view: a push on the same bank while
    another thread reads the view (e.g. ONNX Runtime running a step) changes what it reads, so step one
    session at a time (read, run, then push), as a session naturally does.
    """

    def __init__(self, views: int, length: int, tokens: int, channels: int, dtype: _DType | None = None) -> None:
        """views, tokens, channels: >= 1; length: ring slots per view, >= 0; dtype: "float32" (default) or
        "float16" storage. The storage starts zeroed. Raises ValueError for sizes out of range or a
        storage that cannot be allocated."""

    def push(self, frame_tokens: npt.NDArray[np.float32] | npt.NDArray[np.float16]) -> None:
        """Write one frame of all views, [v, p, c] float32 or float16 (converted to the storage dtype),
        over the oldest ring slot; with length 0 only `frames_pushed` moves. Any memory layout."""

    def set_anchor(self, anchor: npt.NDArray[np.float32] | npt.NDArray[np.float16]) -> None:
        """Store the anchor: [p, c] (copied into every view's anchor slot) or [v, p, c]; it becomes valid
        with age 1 at the next step."""

    def clear_anchor(self) -> None:
        """Mark the anchor slot invalid (the ring is untouched)."""

    def reset(self) -> None:
        """Forget every frame and the anchor, zero the storage and set `frames_pushed` to 0."""

    def storage(self, batched: bool = False) -> npt.NDArray[np.float32] | npt.NDArray[np.float16]:
        """Zero-copy, read-only view of the storage: [v, s, p, c], or [1, v, s, p, c] when `batched`
        (the step graph's `memory`). The view keeps the bank alive; `storage()[None]` is also zero-copy."""

    def ages(self, batched: bool = False) -> npt.NDArray[np.float32]:
        """Frames since each slot was written (see the class docs), float32 [s] or [1, s]; a new array."""

    def valid(self, batched: bool = False) -> npt.NDArray[np.bool_]:
        """True for written ring slots and a set anchor, bool [s] or [1, s]; a new array."""

    @property
    def views(self) -> int: ...
    @property
    def length(self) -> int:
        """Ring slots per view (memory length)."""
    @property
    def slots(self) -> int:
        """s = length + 1."""
    @property
    def tokens(self) -> int: ...
    @property
    def channels(self) -> int: ...
    @property
    def shape(self) -> tuple[int, int, int, int]:
        """(v, s, p, c) of `storage()`."""
    @property
    def dtype(self) -> Literal["float32", "float16"]: ...
    @property
    def frames_pushed(self) -> int:
        """Pushes since construction or the last reset."""
    @property
    def filled(self) -> int:
        """Ring slots holding a frame: min(frames_pushed, length)."""
    @property
    def has_anchor(self) -> bool: ...
