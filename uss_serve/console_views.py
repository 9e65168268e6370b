"""What the operator console shows of a session, as JSON, and its frames as images.

Read on the event loop while the inference worker steps the session: each field is read from the last
finished step (`TrackState.observed`, replaced whole at the end of every step), so a reading is never half of
one step and half of the next. Nothing here slows a step: the frames are the bytes the robot sent (JPEG goes
out as it came; a raw frame is shrunk and encoded only when a console asks for it, off the event loop).

Units: the protocol's (metres, seconds, radians, robot frame +x forward, +y left); pixels of each view's frame.
"""

from __future__ import annotations

import io
import time
from typing import Any

import numpy as np
from uss_client import protocol as P

from uss_serve.session import Session

THUMBNAIL_SIDE = 320  # pixels: a raw frame is shrunk to at most this before it is encoded for the console
FPS_WINDOW_S = 2.0  # seconds: a session with no step in this long shows 0 FPS


def frame_image(frame: np.ndarray | bytes) -> tuple[bytes, str]:
    """A frame as the browser shows it: JPEG bytes as the robot sent them, a raw frame shrunk and JPEG-encoded."""
    if isinstance(frame, bytes):
        return frame, "image/jpeg"
    from PIL import Image

    stride = max(1, -(-max(frame.shape[:2]) // THUMBNAIL_SIDE))  # ceil: the longer side ends up <= THUMBNAIL_SIDE
    out = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(frame[::stride, ::stride])).save(out, format="JPEG", quality=80)
    return out.getvalue(), "image/jpeg"


def _fps(times) -> float:
    """Steps per second over the recent steps, 0 when the session has not stepped lately."""
    stamps = list(times)
    if len(stamps) < 2 or time.perf_counter() - stamps[-1] > FPS_WINDOW_S:
        return 0.0
    return round((len(stamps) - 1) / max(stamps[-1] - stamps[0], 1e-6), 2)


def _floats(value: Any) -> list:
    return np.asarray(value, np.float64).round(4).tolist()


def session_brief(session: Session) -> dict[str, Any]:
    """One row of the session list."""
    st = session.state
    reply = st.observed.reply if st.observed is not None else None
    return {
        "id": session.id,
        "created": session.created,
        "prompt": st.prompt_summary,
        "waiting": st.prompt is None,
        "stopped": st.console_stop,
        "connected": session.owner is not None,
        "epoch": st.epoch,
        "steps": st.steps,
        "fps": _fps(st.step_times),
        "server_ms": reply[P.R_TIMING]["total_ms"] if reply else None,
        "round_trip_ms": st.client_rtt_ms,
        "presence": _floats(reply[P.R_PRESENCE]) if reply else None,
        "hold": reply[P.R_HOLD] if reply else None,
        "last_error": session.last_error,
    }


def session_detail(session: Session) -> dict[str, Any]:
    """One session opened on the console: the brief, plus the last step's views, plan, command and timings."""
    st = session.state
    detail = session_brief(session)
    observed = st.observed
    detail["views"] = [] if observed is None else [{"width": w, "height": h} for h, w in observed.sizes]
    detail["pinned"] = None if st.pinned is None else {"seq": st.pinned.seq}
    if observed is None:
        detail["result"] = None
        return detail
    reply = observed.reply
    detail["result"] = {
        "seq": observed.seq,
        "timestamp": observed.timestamp,
        "waypoints": _floats(reply[P.R_WAYPOINTS]),
        "plan": _floats(reply[P.R_PLAN]),
        "velocity": _floats(reply[P.R_VELOCITY]),
        "fallback": reply[P.R_FALLBACK],
        "hold": reply[P.R_HOLD],
        "dropped": reply[P.R_DROPPED],
        "timing": reply[P.R_TIMING],
    }
    return detail
