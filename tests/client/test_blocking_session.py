"""`uss_client.blocking.BlockingSession` (the simulator's way to the server) against a real uss-serve: one
result per step, in order; and every failure raises what it is instead of being recovered from: an error
reply as ProtocolError with the server's code, no server as OSError, a server gone mid-session as OSError."""

import threading

import numpy as np
import pytest
from server_harness import ServerProcess, free_port, make_frames, model_config, model_file
from uss_client import protocol as P
from uss_client.blocking import BlockingSession, server_metadata
from uss_client.protocol import ProtocolError

BOX = (40, 20, 120, 110)  # pixels of make_frames' 160x120 frames


@pytest.fixture(scope="module")
def views():
    return model_config(model_file()).views


def test_each_step_gets_its_own_result_in_order(server, views):
    with BlockingSession(server.ws, reply_timeout=30) as session:
        metadata = session.connect()
        assert metadata["type"] == P.METADATA and metadata["views"] == views and session.metadata is metadata
        reply = session.start(P.box_prompt(*BOX), make_frames(views, 0), 0.0)
        assert reply["type"] == P.SESSION and reply["result"][P.F_SEQ] == 0
        for i in range(1, 4):
            result = session.step(make_frames(views, i), 0.1 * i)  # seconds on the caller's clock
            assert result["type"] == P.RESULT and result[P.F_SEQ] == i
            assert np.asarray(result[P.R_WAYPOINTS]).shape[-1] == 2 and len(result[P.R_VELOCITY]) == 3
    assert not any(t.name == "uss-blocking-session" for t in threading.enumerate())  # the loop's thread ended


def test_start_connects_first_when_needed_and_metadata_needs_no_session(server, views):
    assert server_metadata(server.http, timeout=30)["views"] == views  # http:// is converted to ws://
    with BlockingSession(server.ws, reply_timeout=30) as session:
        assert session.start(P.text_prompt("the person in the red shirt"), make_frames(views, 0), 0.0)["result"]
        assert session.metadata["type"] == P.METADATA


def test_error_replies_raise_with_the_servers_code(server, views):
    with BlockingSession(server.ws, reply_timeout=30) as session:
        session.start(P.box_prompt(*BOX), make_frames(views, 0), 1.0)
        with pytest.raises(ProtocolError) as exc:
            session.step([b"not a jpeg"] * views, 1.1)
        assert exc.value.code == "bad_image"
        # A timestamp going backwards: a reconnecting robot client would resume; this one says what happened.
        with pytest.raises(ProtocolError) as exc:
            session.step(make_frames(views, 1), 0.5)
        assert exc.value.code == "out_of_order"


def test_no_server_is_an_os_error():
    with BlockingSession(f"ws://127.0.0.1:{free_port()}", reply_timeout=5) as session:
        with pytest.raises(OSError):
            session.connect()


def test_a_server_gone_mid_session_is_an_os_error_not_a_reconnect(views):
    with ServerProcess() as srv, BlockingSession(srv.ws, reply_timeout=30) as session:
        session.start(P.box_prompt(*BOX), make_frames(views, 0), 0.0)
        srv.stop()
        with pytest.raises(OSError):
            session.step(make_frames(views, 1), 0.1)
