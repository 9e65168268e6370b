"""Bearer-token auth: `--token` and $USS_SERVE_TOKEN guard every HTTP route and the WebSocket, and the token
from the environment is never printed."""

import httpx
import pytest
from server_harness import ServerProcess, WsClient
from uss_client import protocol as P


def test_token_auth():
    token = "s3cret-token"
    with ServerProcess("--token", token) as srv, httpx.Client(base_url=srv.http, timeout=60) as client:
        assert "bearer token required" in srv.ready_line
        for path in (P.HTTP_MODEL, "/v2/health/ready", "/metrics", "/docs"):
            r = client.get(path)
            assert r.status_code == 401 and r.json()["code"] == "unauthorized", path
            r = client.get(path, headers={"authorization": "Bearer wrong"})
            assert r.status_code == 401, path
            assert client.get(path, headers={"authorization": f"Bearer {token}"}).status_code == 200, path

        ws = WsClient(srv, read_metadata=False)
        reply = ws.recv()
        assert reply["type"] == P.ERROR and reply["code"] == "unauthorized"
        with pytest.raises(Exception, match="1008"):
            ws.recv(timeout=10)
        with WsClient(srv, token=token) as ok:
            assert ok.metadata["type"] == P.METADATA and ok.metadata["auth"] is True


def test_token_from_the_environment_is_enforced_and_never_printed(uss_serve_cli, monkeypatch):
    token = "env-token-1234"
    with monkeypatch.context() as env:
        env.setenv("USS_SERVE_TOKEN", token)
        helped = uss_serve_cli("--help")
    assert helped.returncode == 0 and "USS_SERVE_TOKEN" in helped.stdout and token not in helped.stdout
    with ServerProcess(env={"USS_SERVE_TOKEN": token}) as srv, httpx.Client(base_url=srv.http, timeout=60) as client:
        assert token not in "\n".join(srv.lines)
        assert client.get(P.HTTP_MODEL).status_code == 401
        assert client.get(P.HTTP_MODEL, headers={"authorization": f"Bearer {token}"}).status_code == 200
