"""msgpack codec for the uss-serve wire protocol, in the openpi convention (REFERENCE.md section 7).

numpy arrays travel as a msgpack map with bytes keys
    {b"__ndarray__": True, b"data": <raw C-order bytes>, b"dtype": dtype.str, b"shape": [d0, d1, ...]}
and numpy scalars as {b"__npgeneric__": True, b"data": <python value>, b"dtype": dtype.str}, so that
openpi-client's `msgpack_numpy` reads what we write and we read what it writes. Everything else is plain
msgpack: maps with str keys, lists, str, bytes (JPEG/PNG payloads), ints, floats, bools, nil.

Decoding is written for untrusted input: only bool/int/uint/float dtypes are accepted (object, void,
complex, datetime, str and structured dtypes are refused, so nothing can smuggle pickles or Python
objects), the byte count must match the shape, and sizes are capped. Every failure raises `CodecError`
with a message that says what was expected; it never shows the payload itself.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

__all__ = ["CodecError", "packb", "unpackb", "ALLOWED_KINDS", "MAX_DIMS"]

# dtype kinds allowed on the wire: b bool, i signed int, u unsigned int, f float.
ALLOWED_KINDS = "biuf"
MAX_DIMS = 8  # no tensor of the protocol has more than 6 axes; this bounds shape parsing
_ND = b"__ndarray__"
_NG = b"__npgeneric__"


class CodecError(ValueError):
    """A message could not be encoded or decoded; the text says what was expected."""


def _check_dtype(dtype_str: Any) -> np.dtype:
    if not isinstance(dtype_str, str | bytes):
        raise CodecError(f"array dtype must be a numpy dtype string such as '<f4', got {type(dtype_str).__name__}")
    if isinstance(dtype_str, bytes):
        dtype_str = dtype_str.decode("ascii", errors="replace")
    if len(dtype_str) > 8:
        # Structured dtype strings are long; plain ones ('<f4', '|u1', '|b1') are at most 4 characters.
        raise CodecError(f"array dtype must be a plain numpy dtype string such as '<f4', got {dtype_str[:16]!r}")
    try:
        dtype = np.dtype(dtype_str)
    except (TypeError, ValueError):
        raise CodecError(f"array dtype {dtype_str!r} is not a numpy dtype string (expected e.g. '<f4')") from None
    if dtype.kind not in ALLOWED_KINDS or dtype.fields is not None or dtype.subdtype is not None:
        raise CodecError(f"array dtype {dtype_str!r} is not allowed (allowed: bool, int, uint, float)")
    return dtype


def _encode(obj: Any) -> Any:
    """msgpack `default` hook: numpy arrays and scalars to the openpi maps."""
    if isinstance(obj, np.ndarray | np.generic):
        if obj.dtype.kind not in ALLOWED_KINDS or obj.dtype.fields is not None:
            raise CodecError(f"cannot send numpy dtype {obj.dtype} (allowed: bool, int, uint, float)")
        if isinstance(obj, np.ndarray):
            return {_ND: True, b"data": obj.tobytes(order="C"), b"dtype": obj.dtype.str, b"shape": list(obj.shape)}
        return {_NG: True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise CodecError(f"cannot encode a {type(obj).__name__} (allowed: numpy arrays, dict, list, str, bytes, numbers)")


def _decode(obj: dict) -> Any:
    """msgpack `object_hook`: the openpi maps back to numpy; other maps unchanged."""
    if _ND in obj:
        dtype = _check_dtype(obj.get(b"dtype"))
        shape = obj.get(b"shape")
        if not isinstance(shape, list | tuple) or len(shape) > MAX_DIMS:
            raise CodecError(f"array shape must be a list of at most {MAX_DIMS} non-negative ints, got {shape!r:.60}")
        if not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape):
            raise CodecError(f"array shape must be a list of non-negative ints, got {list(shape)!r:.60}")
        data = obj.get(b"data")
        if not isinstance(data, bytes):
            raise CodecError(f"array data must be msgpack bin (bytes), got {type(data).__name__}")
        expected = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        if len(data) != expected:
            raise CodecError(
                f"array data has {len(data)} bytes but shape {list(shape)} of dtype {dtype.str} needs {expected}"
            )
        # Read-only view over the received bytes: no copy; callers copy when they need to write.
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    if _NG in obj:
        dtype = _check_dtype(obj.get(b"dtype"))
        value = obj.get(b"data")
        if not isinstance(value, bool | int | float):
            raise CodecError(f"numpy scalar data must be a number, got {type(value).__name__}")
        try:
            return dtype.type(value)
        except (OverflowError, ValueError):
            raise CodecError(f"numpy scalar {value!r} does not fit dtype {dtype.str}") from None
    return obj


def packb(obj: Any) -> bytes:
    """Encode a message (dict of plain values and numpy arrays) to msgpack bytes."""
    try:
        return msgpack.packb(obj, default=_encode, use_bin_type=True)
    except CodecError:
        raise
    except (TypeError, ValueError, OverflowError) as exc:
        raise CodecError(f"cannot encode message: {exc}") from None


def unpackb(data: bytes, max_bytes: int = 64 * 1024 * 1024) -> Any:
    """Decode msgpack bytes from an untrusted peer. Raises CodecError with a readable reason."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise CodecError(f"a msgpack message must be bytes, got {type(data).__name__}")
    if len(data) > max_bytes:
        raise CodecError(f"message of {len(data)} bytes is over the limit of {max_bytes} bytes")
    try:
        return msgpack.unpackb(
            data,
            object_hook=_decode,
            raw=False,
            strict_map_key=False,  # array maps use bytes keys; message maps use str keys
            ext_hook=_refuse_ext,
        )
    except CodecError:
        raise
    except msgpack.ExtraData:
        raise CodecError("message has trailing bytes after one msgpack object") from None
    except (ValueError, TypeError, msgpack.UnpackException, RecursionError) as exc:
        raise CodecError(f"not a valid msgpack message ({type(exc).__name__})") from None


def _refuse_ext(code: int, data: bytes) -> Any:
    raise CodecError(f"msgpack extension types are not part of the protocol (got ext type {code})")
