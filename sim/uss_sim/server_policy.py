"""Drive the simulated robot with a running uss-serve, through the robot client's protocol client.

One session per episode on its own connection (`uss_client.blocking.BlockingSession`): read the server's
metadata, `start` with the prompt and the first frames (with the rig's intrinsics and poses), then one `step`
per control step, waiting for its result before the robot moves (a closed loop with no frame dropped). The
start reply already carries the result of the first frames, so the first action needs no extra round trip.
"""

from __future__ import annotations

import numpy as np
from uss_client import protocol as P
from uss_client.blocking import BlockingSession, server_metadata
from uss_client.jpeg import FrameEncoder, JpegEncoder

from .policies import Action
from .sim_robot import CONTROL_DT, SimRobot
from .wire_prompt import protocol_prompt


class ServerPolicy:
    name = "server"

    def __init__(self, url: str, timeout: float = 60.0, token: str | None = None, jpeg_quality: int | None = None):
        if not url.startswith(("ws://", "wss://")):
            raise ValueError(f"server url must start with ws:// or wss://, got {url!r}")
        self.url, self.timeout, self.token = url, timeout, token  # timeout: seconds to wait for any reply
        # The views as the robot client sends them (JPEG of this quality), or raw uint8 arrays.
        self.encoder = FrameEncoder(None if jpeg_quality is None else JpegEncoder(jpeg_quality))
        if jpeg_quality is not None:  # the report says how the frames went
            self.name = f"server (JPEG q{jpeg_quality})"
        self.session: BlockingSession | None = None
        self._pending: dict | None = None  # the start reply's result, the first action
        self.server_ms: list[float] = []  # server-side total per step, from its timing field

    @property
    def metadata(self) -> dict | None:
        """The server's metadata message of the current episode's connection."""
        return None if self.session is None else self.session.metadata

    def input_size(self) -> int | None:
        """The model's input side in pixels from the server's metadata (one short connection); None when the
        server cannot be reached or does not say (the run itself then reports why)."""
        try:
            size = server_metadata(self.url, self.token, self.timeout).get("input_size")
        except (OSError, P.ProtocolError):
            return None
        return int(size[0]) if isinstance(size, list | tuple) and size else None

    def start(self, robot: SimRobot, prompt: str) -> None:
        self.close()
        self.session = BlockingSession(self.url, self.token, reply_timeout=self.timeout)
        metadata = self.session.connect()
        views = metadata.get("views")
        if views != robot.views:
            raise ValueError(
                f"the server's model takes {views} views; the robot has {robot.views} (use --views {views})"
            )
        if prompt not in metadata.get("prompt_types", P.PROMPT_TYPES):
            raise ValueError(
                f"the server's model does not take {prompt!r} prompts (it takes {metadata['prompt_types']})"
            )
        message = protocol_prompt(robot.prompts, prompt)
        self.encoder.match_model(metadata)
        frames = self.encoder.encode(list(robot.frames()))
        reply = self.session.start(message, frames, self._timestamp(robot), robot.intrinsics, robot.poses)
        self._pending = reply["result"]

    @staticmethod
    def _timestamp(robot: SimRobot) -> float:
        return robot.step_count * CONTROL_DT  # simulated capture time, seconds

    def act(self, robot: SimRobot) -> Action:
        if self.session is None:
            raise RuntimeError("ServerPolicy.act before start()")
        if self._pending is not None:
            result, self._pending = self._pending, None
        else:
            result = self.session.step(self.encoder.encode(list(robot.frames())), self._timestamp(robot))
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
        if self.session is not None:
            session, self.session = self.session, None
            session.close()
