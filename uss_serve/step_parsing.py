"""Wire parsing of the messages that carry frames: step, and start / prompt (which step their frames too).

Runs on the event loop, before anything is queued, so a malformed message is refused cheaply and never
reaches the inference worker. Checks form only (types, shapes, dtypes, JPEG headers, finite numbers);
the order and epoch checks need the session's state and are `TrackState.prepare`'s.

Dims: v views, H/W frame pixels.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from uss_client import protocol as P
from uss_client.protocol import ProtocolError, as_array, check_type, require

JPEG_SOI = b"\xff\xd8"  # every JPEG starts with this marker; cheap early refusal of other bytes
MAX_FRAME_SIDE = 4096  # pixels; bounds decode memory (a small JPEG can claim 32k x 32k) and covers 4K cameras
_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}  # start-of-frame markers carry the size


@dataclass
class StepRequest:
    """A step (or the frames of a start / re-prompt), checked for form."""

    frames: list[np.ndarray | bytes]  # one per view: uint8 [H, W, 3] RGB or JPEG bytes
    timestamp: float  # seconds, robot clock
    seq: int
    epoch: int | None  # None for start / re-prompt (they open the epoch)
    received: float = field(default_factory=time.perf_counter)  # server clock, for queue_ms / total_ms
    request_id: Any = None
    last_rtt_ms: float | None = None  # the client's round trip of its previous step, for the console
    sizes: list[tuple[int, int]] | None = None  # (H, W) per view, read off the frames (parse_frames reads them)

    def frame_sizes(self) -> list[tuple[int, int]]:
        """(H, W) per view: a raw frame's shape, a JPEG's frame header; read once."""
        if self.sizes is None:
            self.sizes = [frame_size(f, f"frames[{i}]") for i, f in enumerate(self.frames)]
        return self.sizes


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(H, W) from a JPEG's start-of-frame header without decoding, or None if no header is found."""
    i = 2
    while i + 9 <= len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        length = int.from_bytes(data[i + 2 : i + 4], "big")
        if marker in _SOF_MARKERS:
            return int.from_bytes(data[i + 5 : i + 7], "big"), int.from_bytes(data[i + 7 : i + 9], "big")
        i += 2 + length
    return None


def frame_size(frame: np.ndarray | bytes, name: str) -> tuple[int, int]:
    """(H, W) of a raw frame, or of a JPEG from its frame header; a JPEG without one is `bad_image`."""
    if not isinstance(frame, bytes):
        return frame.shape[0], frame.shape[1]
    size = jpeg_size(frame)
    if size is None:
        raise ProtocolError("bad_image", f"{name} is not decodable JPEG: no frame header (SOF) before its data")
    return size


def parse_frames(value: Any, views: int) -> tuple[list[np.ndarray | bytes], list[tuple[int, int]]]:
    """The frames of a message, checked for form, and their (H, W) per view."""
    check_type(value, P.F_FRAMES, list)
    if len(value) != views:
        raise ProtocolError("bad_shape", f"frames must hold one frame per view ({views}), got {len(value)}")
    frames: list[np.ndarray | bytes] = []
    sizes: list[tuple[int, int]] = []
    for i, frame in enumerate(value):
        if isinstance(frame, bytes):
            if not frame.startswith(JPEG_SOI):
                raise ProtocolError("bad_image", f"frames[{i}] bytes are not JPEG (no FF D8 start marker)")
            size = frame_size(frame, f"frames[{i}]")
            if max(size) > MAX_FRAME_SIDE:
                raise ProtocolError(
                    "bad_image",
                    f"frames[{i}] is a {size[1]}x{size[0]} JPEG; the largest side accepted is {MAX_FRAME_SIDE} pixels",
                )
            frames.append(frame)
            sizes.append(size)
            continue
        if isinstance(frame, list):  # JSON body
            frame = as_array(frame, f"frames[{i}]", np.uint8, (None, None, 3))
        if not isinstance(frame, np.ndarray):
            raise ProtocolError(
                "bad_image",
                f"frames[{i}] must be a uint8 [H, W, 3] RGB array or JPEG bytes, got {type(frame).__name__}",
            )
        if frame.dtype != np.uint8:
            raise ProtocolError("bad_dtype", f"frames[{i}] must have dtype uint8 (RGB levels), got {frame.dtype}")
        if (
            frame.ndim != 3
            or frame.shape[2] != 3
            or not 1 <= min(frame.shape[:2]) <= max(frame.shape[:2]) <= MAX_FRAME_SIDE
        ):
            raise ProtocolError(
                "bad_shape",
                f"frames[{i}] must have shape [H, W, 3] (RGB, sides 1..{MAX_FRAME_SIDE}), got {list(frame.shape)}",
            )
        frames.append(frame)
        sizes.append(frame_size(frame, f"frames[{i}]"))
    return frames, sizes


def parse_step(msg: dict[str, Any], views: int, received: float, opening: bool = False) -> StepRequest:
    """A step message's frames, timestamp, seq and epoch; `opening` for start / re-prompt (no epoch)."""
    where = msg.get(P.F_TYPE, "message")
    frames, sizes = parse_frames(require(msg, P.F_FRAMES, list, where=where), views)
    timestamp = float(require(msg, P.F_TIMESTAMP, (int, float), where=where))
    if not math.isfinite(timestamp):
        raise ProtocolError("bad_field", f"{where} field 'timestamp' must be finite seconds, got {timestamp}")
    if opening:
        seq = P.optional(msg, P.F_SEQ, int, default=0, where=where)
        epoch = None
    else:
        seq = require(msg, P.F_SEQ, int, where=where)
        epoch = require(msg, P.F_EPOCH, int, where=where)
    rtt = P.optional(msg, P.F_LAST_RTT, (int, float), where=where)
    if rtt is not None and not (math.isfinite(rtt) and rtt >= 0):
        raise ProtocolError("bad_field", f"{where} field {P.F_LAST_RTT!r} must be finite milliseconds >= 0, got {rtt}")
    last_rtt = None if rtt is None else float(rtt)
    return StepRequest(frames, timestamp, seq, epoch, received, msg.get(P.F_ID), last_rtt, sizes)


def parse_geometry(msg: dict[str, Any], views: int) -> tuple[np.ndarray | None, np.ndarray | None]:
    """A start message's camera geometry: intrinsics f32 [v, 4] (fx, fy, cx, cy in the frame's pixels) and poses
    f32 [v, 7] (camera in the robot frame: x, y, z metres, then the unit quaternion qw, qx, qy, qz); both None
    when the message has neither."""
    intr, poses = msg.get(P.F_INTRINSICS), msg.get(P.F_POSES)
    if (intr is None) != (poses is None):
        raise ProtocolError("missing_field", "intrinsics and poses must be given together (the 3D code needs both)")
    if intr is None:
        return None, None
    intr = as_array(intr, P.F_INTRINSICS, np.float32, (views, 4), allow_cast=True)
    poses = as_array(poses, P.F_POSES, np.float32, (views, 7), allow_cast=True)
    if not np.all(intr[:, :2] > 0):
        raise ProtocolError("bad_geometry", "intrinsics fx and fy must be > 0 pixels")
    norms = np.linalg.norm(poses[:, 3:], axis=1)
    if not np.all(np.abs(norms - 1) < 1e-3):
        raise ProtocolError(
            "bad_geometry", f"poses quaternions (qw, qx, qy, qz) must be unit length, got norms {norms}"
        )
    return intr, poses
