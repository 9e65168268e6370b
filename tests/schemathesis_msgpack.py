"""Schemathesis hooks: msgpack bodies, both ways, with the protocol's own codec.

`schemathesis run` loads this file through the repository's schemathesis.toml, so the routes' msgpack media
type is exercised like the JSON one: generated bodies are packed with `uss_client.codec`, and msgpack replies
are unpacked (openpi arrays as nested lists) to be checked against the same schemas as JSON replies.
"""

import numpy as np
import schemathesis
from uss_client import codec
from uss_client import protocol as P


def _packable(value):
    """JSON's integers are unbounded, msgpack's end at 64 bits: a larger one (only ever generated as a value that
    breaks the schema) travels as a float, which breaks it the same way."""
    if isinstance(value, dict):
        return {k: _packable(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_packable(v) for v in value]
    if isinstance(value, int) and not isinstance(value, bool) and not -(2**63) <= value < 2**64:
        return float(value)
    return value


@schemathesis.serializer(P.MSGPACK)
def pack(ctx, value):
    return codec.packb(_packable(value))


def _listed(value):
    if isinstance(value, dict):
        return {k: _listed(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_listed(v) for v in value]
    if isinstance(value, np.ndarray | np.generic):
        return value.tolist()
    return value


@schemathesis.deserializer(P.MSGPACK)
def unpack(ctx, response):
    return _listed(codec.unpackb(response.content))
