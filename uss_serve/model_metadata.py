"""The metadata message: what a client learns about the served model before it sends anything.

It is the first message on every WebSocket connection and the body of GET /v1/model. The model's provenance
is passed through `public_provenance`, so no path of the machine that exported or trained the model reaches
a client.
"""

from __future__ import annotations

import dataclasses
import re
from typing import Any

from uss_client import protocol as P

from uss_serve import __version__
from uss_serve.engine import Engine
from uss_serve.settings import Settings
from uss_serve.tokenizer import MAX_PROMPT_CHARS

_ABSOLUTE_PATH = re.compile(r"^(?:/|~|[A-Za-z]:[\\/])")


def metadata_message(engine: Engine, settings: Settings, version: int = P.PROTOCOL_VERSION) -> dict[str, Any]:
    """The model, its input and output sizes, and the server's limits (sizes in pixels, times in seconds), for a
    client spoken to in protocol `version`."""
    cfg = engine.config
    return {
        P.F_TYPE: P.METADATA,
        "protocol_version": version,
        "server_version": __version__,
        "model": {
            "file": engine.path.name,
            "config": cfg.name,
            "untrained": engine.untrained,
            "provenance": public_provenance(engine.provenance),
            "tokenizer": engine.metadata["tokenizer"],
        },
        "views": cfg.views,
        "input_size": [cfg.image_size, cfg.image_size],
        "num_waypoints": cfg.num_waypoints,
        "waypoint_dt": cfg.waypoint_dt,
        "memory_length": cfg.memory_length,
        "prompt_types": list(engine.metadata.get("prompt_types", P.PROMPT_TYPES)),
        "frame_formats": ["rgb8", "jpeg"],
        "limits": {
            "max_payload_bytes": settings.max_payload_bytes,
            "max_sessions": settings.max_sessions,
            "session_idle_timeout_s": settings.session_idle_timeout,
            "max_text_chars": MAX_PROMPT_CHARS,
            "max_text_tokens": cfg.text.context_length - 2,
            "velocity": dataclasses.asdict(settings.velocity),
        },
        "device": engine.device,
        "batch_max": settings.batch_max,
        "auth": settings.token is not None,
    }


def public_provenance(provenance: dict[str, Any]) -> dict[str, Any]:
    """Provenance for clients: file names only, never the exporting or training machine's paths. Top-level
    strings are file fields (cut to their last component); deeper down (the training recipe, the evaluation
    notes) only absolute paths are cut, so that prose such as "SR/TR/CR" passes unchanged."""
    return {k: _file_name(v) if isinstance(v, str) else _strip_paths(v) for k, v in provenance.items()}


def _strip_paths(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _strip_paths(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_strip_paths(v) for v in value]
    if isinstance(value, str) and _ABSOLUTE_PATH.match(value):
        return _file_name(value)
    return value


def _file_name(path: str) -> str:
    return re.split(r"[\\/]", path)[-1]
