"""The Rust hot path of uss-serve, re-exported from the compiled extension `uss_serve._core`.

Frame preprocessing (uint8 RGB or JPEG -> normalised [v, 3, h, w]), RoIAlign prompt pooling over
token-major encoder output, the per-session memory bank, and the waypoint -> velocity rule. Every
function checks its arguments and raises ValueError/TypeError naming the argument; the work runs with
the GIL released. The documented signatures are in `_core.pyi`.
"""

from uss_serve._core import (
    MemoryBank,
    decode_jpeg,
    get_num_threads,
    preprocess,
    preprocess_jpeg,
    roi_align,
    set_num_threads,
    waypoints_to_velocity,
)

__all__ = [
    "MemoryBank",
    "decode_jpeg",
    "get_num_threads",
    "preprocess",
    "preprocess_jpeg",
    "roi_align",
    "set_num_threads",
    "waypoints_to_velocity",
]
