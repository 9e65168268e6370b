"""Draining: what a SIGTERM does, so that a replica can leave a fleet (a rolling restart) and lose no robot.

1. Readiness turns 503 and new sessions and connections are refused (`not_ready`): the balancer's health
   check takes the replica out of rotation, and a handshake refused with 503 is retried on another replica.
2. Every WebSocket client that speaks protocol version 2 is sent `move {reason, deadline_s}`, and every HTTP
   step reply carries the same notice as its `move` field: the client opens a new session elsewhere (through
   the balancer) while this server still steps its frames, then closes the one here.
3. Steps go on until every connection has gone, every session opened over HTTP and still in use (a call in
   the last second) is closed and no session has an operation in flight, or until `--drain-timeout` seconds
   have passed; then uvicorn shuts down as on any exit (a version-1 WebSocket client, which was told nothing,
   then reconnects and re-creates its session as after any lost server; an HTTP client that ignores the
   notice finds the server gone).

A second SIGTERM, or SIGINT, exits at once, as uvicorn does.
"""

from __future__ import annotations

import asyncio
import logging
import signal
import time
from types import FrameType

import uvicorn
from fastapi import FastAPI

from uss_serve.protocol_operations import ProtocolOperations

log = logging.getLogger("uss_serve")
POLL_S = 0.05  # how often the drain looks whether the clients have gone


async def drain(ops: ProtocolOperations, timeout: float) -> None:
    """Steps 1-3 above; returns when the server may exit."""
    end = time.monotonic() + timeout
    ops.drain_ends = end
    ops.metrics.ready.set(0)
    told = 0
    for connection in list(ops.connections):
        if connection.version >= 2:
            connection.tell(ops.move_notice())
            told += 1
    log.warning("draining: told %d of %d connections to move; exiting within %g s", told, len(ops.connections), timeout)
    while time.monotonic() < end and (ops.connections or ops.sessions.any_busy or ops.sessions.any_over_http):
        await asyncio.sleep(POLL_S)
    if ops.connections or ops.sessions.any_over_http:
        left = len(ops.connections), ops.sessions.count
        log.warning("drained: timed out with %d connections and %d sessions left", *left)
    else:
        log.warning("drained: every client has moved")


class DrainingServer(uvicorn.Server):
    """uvicorn's server with a SIGTERM that drains first (`drain`); with `timeout` 0 it exits at once."""

    def __init__(self, config: uvicorn.Config, app: FastAPI, timeout: float) -> None:
        super().__init__(config)
        self.app = app
        self.timeout = timeout
        self._loop: asyncio.AbstractEventLoop | None = None
        self._draining = False

    async def startup(self, sockets=None) -> None:
        self._loop = asyncio.get_running_loop()
        await super().startup(sockets)

    def handle_exit(self, sig: int, frame: FrameType | None) -> None:
        ops = getattr(self.app.state, "operations", None)
        if sig != signal.SIGTERM or self._draining or self.timeout <= 0 or self._loop is None or ops is None:
            super().handle_exit(sig, frame)
            return
        self._draining = True
        self._captured_signals.append(sig)  # uvicorn raises it again once it has shut down, as for any signal
        self._loop.call_soon_threadsafe(lambda: self._loop.create_task(self._drain_then_exit(ops)))

    async def _drain_then_exit(self, ops: ProtocolOperations) -> None:
        try:
            await drain(ops, self.timeout)
        finally:
            self.should_exit = True
