"""uss-robot's connection helpers: the stream URL from --server and the reconnect backoff."""

import pytest
from uss_client.connection import Backoff, stream_url


def test_stream_url_and_backoff():
    assert stream_url("ws://h:8000") == "ws://h:8000/v1/stream"
    assert stream_url("http://h:8000/") == "ws://h:8000/v1/stream"
    assert stream_url("wss://h/v1/stream") == "wss://h/v1/stream"
    with pytest.raises(ValueError, match="--server must start with ws://"):
        stream_url("ftp://h")
    delays = Backoff(first=0.1, cap=1.0, jitter=0.0).delays()
    assert [round(next(delays), 3) for _ in range(6)] == [0.1, 0.2, 0.4, 0.8, 1.0, 1.0]
