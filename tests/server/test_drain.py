"""A SIGTERM drains a real `uss-serve`: readiness turns 503, new sessions and handshakes are refused, a
version-2 client is told to move and a version-1 client is told nothing, the sessions open are still
stepped, and the server exits once its clients have gone."""

import signal

import httpx
import pytest
from server_harness import ServerProcess, WsClient, make_frames
from uss_client import codec
from uss_client import protocol as P
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

HW = (60, 80)


def _start(ws, views, seed):
    reply = ws.request(P.start_message(P.point_prompt(40, 30), make_frames(views, seed, HW), 0.0))
    assert reply["type"] == P.SESSION, reply
    return reply


def test_sigterm_drains(views):
    with ServerProcess("--drain-timeout", "60") as server:
        old = WsClient(server)  # names no protocol version: version 1
        new = connect(
            server.ws, additional_headers={P.PROTOCOL_HEADER: "2"}, max_size=None, open_timeout=30
        ).__enter__()
        assert old.metadata["protocol_version"] == 1
        assert codec.unpackb(new.recv(timeout=30))["protocol_version"] == 2
        _start(old, views, 0)
        new.send(codec.packb(P.start_message(P.point_prompt(40, 30), make_frames(views, 1, HW), 0.0)))
        assert codec.unpackb(new.recv(timeout=60))["type"] == P.SESSION

        server.proc.send_signal(signal.SIGTERM)
        move = codec.unpackb(new.recv(timeout=30))
        assert move["type"] == P.MOVE and move["reason"] == "draining" and move["deadline_s"] == 60
        assert httpx.get(f"{server.http}/v2/health/ready").status_code == 503
        with pytest.raises(InvalidStatus) as refused:  # a balancer retries this handshake elsewhere
            connect(server.ws, open_timeout=30)
        assert refused.value.response.status_code == 503
        r = httpx.post(
            f"{server.http}{P.HTTP_SESSIONS}",
            json={
                "prompt": {"type": "text", "text": "a man"},
                "frames": [f.tolist() for f in make_frames(views, 2, HW)],
            }
            | {"timestamp": 0.0},
            timeout=60,
        )
        assert (r.status_code, r.json()["code"]) == (503, "not_ready")

        # The sessions open are still served; the version-1 client got no message it does not know.
        reply = old.request(P.step_message(make_frames(views, 3, HW), 1.0, 1, 0))
        assert reply["type"] == P.RESULT, reply
        new.send(codec.packb(P.step_message(make_frames(views, 4, HW), 1.0, 1, 0)))
        assert codec.unpackb(new.recv(timeout=60))["type"] == P.RESULT

        assert server.proc.poll() is None  # clients still connected: it waits for them
        old.close()
        new.close()
        server.proc.wait(timeout=60)  # all gone: it exits by itself, long before the drain timeout
        assert any("draining: told 1 of 2 connections to move" in line for line in server.lines)
