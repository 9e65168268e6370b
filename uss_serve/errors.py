"""The server's one error schema: every failure reaches a client as {code, message}, never a traceback.

Codes and their HTTP statuses are the protocol's (`uss_client.protocol.ERROR_CODES`). Unexpected exceptions
are logged here with their traceback and sent as `internal` with a fixed message, so no server path or
library detail leaks to a client.
"""

from __future__ import annotations

import logging

from uss_client import codec
from uss_client.protocol import ProtocolError

__all__ = ["ProtocolError", "internal_error", "as_protocol_error", "codec_error"]

log = logging.getLogger("uss_serve")


def internal_error(exc: BaseException, context: str) -> ProtocolError:
    """Log an unexpected exception (with traceback) and return the error a client may see."""
    log.error("internal error during %s", context, exc_info=(type(exc), exc, exc.__traceback__))
    return ProtocolError("internal", f"the server failed during {context}; the error is in the server log")


def as_protocol_error(exc: BaseException, context: str) -> ProtocolError:
    """A ProtocolError passes through; anything else becomes a logged `internal` error."""
    if isinstance(exc, ProtocolError):
        return exc
    return internal_error(exc, context)


def codec_error(exc: codec.CodecError) -> ProtocolError:
    """A msgpack decoding failure as the client hears it: `bad_array` for array fields, else `bad_message`."""
    code = "bad_array" if "array" in str(exc) or "dtype" in str(exc) else "bad_message"
    return ProtocolError(code, str(exc))
