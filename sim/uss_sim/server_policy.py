"""Drive the simulated robot with a running uss-serve, over the real wire protocol (uss_client.protocol).

One WebSocket session per episode: read the server's metadata, `start` with the prompt and the first
frames (with the rig's intrinsics and poses), then one `step` per control step, waiting for its result
before the robot moves (a closed loop with no frame dropped). The start reply already carries the result
of the first frames, so the first action needs no extra round trip.

This is the transport the robot client's `--source sim` replaces; it is kept to this one small class.
"""

from __future__ import annotations

import time

import numpy as np
from uss_client import codec
from uss_client import protocol as P
from websockets.sync.client import connect

from .policies import Action
from .sim_robot import CONTROL_DT, SimRobot


class ServerPolicy:
    name = "server"

    def __init__(self, url: str, timeout: float = 60.0, token: str | None = None):
        if not url.startswith(("ws://", "wss://")):
            raise ValueError(f"server url must start with ws:// or wss://, got {url!r}")
        if not url.rstrip("/").endswith(P.WS_PATH):
            url = url.rstrip("/") + P.WS_PATH
        self.url, self.timeout, self.token = url, timeout, token
        self.ws = None
        self.metadata: dict | None = None
        self.epoch = 0
        self.seq = 0
        self._pending: dict | None = None
        self.server_ms: list[float] = []  # server-side total per step, from its timing field

    def _request(self, msg: dict) -> dict:
        self.ws.send(codec.packb(msg))
        while True:
            reply = codec.unpackb(self.ws.recv(timeout=self.timeout))
            if reply.get(P.F_TYPE) != P.DROPPED:  # a drop is followed by the newer frame's result
                return P.raise_if_error(reply)

    def start(self, robot: SimRobot, prompt: str) -> None:
        self.close()
        headers = {"Authorization": f"Bearer {self.token}"} if self.token else None
        # Entered as a context manager (websockets >= 15 warns otherwise); left in close().
        self.ws = connect(self.url, additional_headers=headers, open_timeout=self.timeout, max_size=None).__enter__()
        self.metadata = P.raise_if_error(codec.unpackb(self.ws.recv(timeout=self.timeout)))
        views = self.metadata.get("views")
        if views != robot.views:
            raise ValueError(
                f"the server's model takes {views} views; the robot has {robot.views} (use --views {views})"
            )
        if prompt not in self.metadata.get("prompt_types", P.PROMPT_TYPES):
            raise ValueError(
                f"the server's model does not take {prompt!r} prompts (it takes {self.metadata['prompt_types']})"
            )
        p = robot.prompts
        if prompt == "text":
            msg = P.text_prompt(p.text)
        elif prompt == "point":
            msg = P.point_prompt(float(p.point[0]), float(p.point[1]), p.view)
        elif prompt == "box":
            msg = P.box_prompt(*(float(v) for v in p.box), view=p.view)
        elif prompt == "mask":
            msg = P.mask_prompt(p.mask.astype(np.uint8), p.view)
        else:
            raise ValueError(f"prompt must be one of {', '.join(P.PROMPT_TYPES)}, got {prompt!r}")
        reply = self._request(
            P.start_message(msg, list(robot.frames()), self._timestamp(robot), robot.intrinsics, robot.poses)
        )
        self.epoch = int(reply.get(P.F_EPOCH, 0))
        self.seq = 0
        self._pending = reply["result"]

    @staticmethod
    def _timestamp(robot: SimRobot) -> float:
        return robot.step_count * CONTROL_DT  # simulated capture time, seconds

    def act(self, robot: SimRobot) -> Action:
        if self.ws is None:
            raise RuntimeError("ServerPolicy.act before start()")
        if self._pending is not None:
            result, self._pending = self._pending, None
        else:
            self.seq += 1
            result = self._request(P.step_message(list(robot.frames()), self._timestamp(robot), self.seq, self.epoch))
        timing = result.get(P.R_TIMING) or {}
        if "total_ms" in timing:
            self.server_ms.append(float(timing["total_ms"]))
        vx, vy, wz = (float(v) for v in np.asarray(result[P.R_VELOCITY], dtype=np.float64))
        return Action(
            vx,
            vy,
            wz,
            np.asarray(result[P.R_WAYPOINTS], dtype=np.float32),
            np.asarray(result[P.R_PRESENCE], dtype=np.float32),
        )

    def close(self) -> None:
        if self.ws is not None:
            try:
                self.ws.send(codec.packb(P.close_message()))
            except Exception:  # noqa: BLE001 - closing a connection that already went is fine
                pass
            self.ws.__exit__(None, None, None)
            self.ws = None


def wait_for_server(url: str, timeout: float = 30.0) -> None:
    """Block until a WebSocket connection to `url` opens (or raise TimeoutError)."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            with connect(url if url.rstrip("/").endswith(P.WS_PATH) else url.rstrip("/") + P.WS_PATH, open_timeout=2):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise TimeoutError(f"no uss-serve answered at {url} within {timeout} s") from None
            time.sleep(0.2)
