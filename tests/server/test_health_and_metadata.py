"""Health, readiness and metrics of a real `uss-serve` process, readiness only after warm-up (in-process), and
the model metadata clients get (provenance with file names only)."""

import threading
import time

import httpx
from server_harness import (
    WsClient,
    metric_sample,
    model_file,
    model_metadata,
)
from test_sessions import _frames, _start
from uss_client import protocol as P


def test_health_ready_and_metrics(server, views):
    with httpx.Client(base_url=server.http, timeout=60) as client:
        assert client.get("/v2/health/live").json() == {"live": True}
        assert client.get("/v2/health/ready").json() == {"ready": True}
        paths = client.get("/openapi.json").json()["paths"]  # the HTTP part of the protocol, documented
        assert {P.HTTP_SESSIONS, P.HTTP_SESSIONS + "/{session_id}/step", P.HTTP_MODEL} <= set(paths)
        meta = client.get(P.HTTP_MODEL).json()
        assert meta["views"] == views and meta["protocol_version"] == 1  # no X-USS-Protocol header: version 1
        assert client.get(P.HTTP_MODEL, headers={P.PROTOCOL_HEADER: "2"}).json()["protocol_version"] == 2
        # The model file's own provenance decides what the server reports (the embedded default is trained).
        untrained = not model_metadata(model_file())["provenance"].get("trained", False)
        assert meta["model"]["untrained"] is untrained and set(meta["prompt_types"]) == set(P.PROMPT_TYPES)
        assert not [v for v in _strings(meta["model"]["provenance"]) if v.startswith(("/", "~"))]  # no paths
        with WsClient(server) as ws:
            _start(ws, views)
            ws.request(P.step_message(_frames(views, 1), 0.1, 1, 5))  # an error, to be counted
            text = client.get("/metrics").text
    for phase in ("queue", "decode", "preprocess", "inference", "postprocess", "total"):
        assert metric_sample(text, "uss_step_phase_seconds_count", f'phase="{phase}"') >= 1
    assert metric_sample(text, "uss_errors_total", 'code="bad_field"') >= 1
    assert metric_sample(text, "uss_requests_total", 'transport="ws",type="step"') >= 1
    assert metric_sample(text, "uss_sessions") >= 1 and metric_sample(text, "uss_ready") == 1
    assert "uss_queue_depth" in text
    assert ("UNTRAINED" in server.ready_line) is untrained and "loopback only" in server.ready_line
    console = f"{server.http}/console"  # the ready line tells a new user where the console is, and it answers there
    assert f"operator console {console} in a browser" in server.ready_line
    assert httpx.get(console, timeout=60).status_code == 200
    assert untrained or "trained weights from" in server.ready_line


def test_ready_only_after_warm_up():
    """In-process: while warm-up has not finished, readiness is 503 and sessions are refused as not_ready."""
    from fastapi.testclient import TestClient

    from uss_serve.app import create_app
    from uss_serve.engine import Engine
    from uss_serve.settings import Settings

    engine = Engine(model_file(), threads=1)
    release = threading.Event()
    real_warm_up = engine.warm_up
    engine.warm_up = lambda: (release.wait(30), real_warm_up())[1]
    with TestClient(create_app(Settings(model=model_file()), engine)) as client:
        assert client.get("/v2/health/live").status_code == 200
        r = client.get("/v2/health/ready")
        assert r.status_code == 503 and r.json()["code"] == "not_ready"
        r = client.post(P.HTTP_SESSIONS, json={})
        assert r.status_code == 503 and r.json()["code"] == "not_ready"
        release.set()
        for _ in range(100):
            if client.get("/v2/health/ready").status_code == 200:
                break
            time.sleep(0.05)
        assert client.get("/v2/health/ready").json() == {"ready": True}


def _strings(value):
    """Every string inside a JSON value."""
    if isinstance(value, dict):
        return [s for v in value.values() for s in _strings(v)]
    if isinstance(value, list):
        return [s for v in value for s in _strings(v)]
    return [value] if isinstance(value, str) else []


def test_provenance_for_clients_keeps_file_names_only():
    from uss_serve.model_metadata import public_provenance

    got = public_provenance(
        {
            "source": "/home/me/runs/uss.pt",
            "recipe": {"data": ["/work/runs/data", "C:\\runs\\dagger"]},
            "evaluation": {"how": "SR/TR/CR through uss-serve", "lineage": ["~/p1/uss.pt"]},
            "seed": 0,
        }
    )
    assert got == {
        "source": "uss.pt",
        "recipe": {"data": ["data", "dagger"]},
        "evaluation": {"how": "SR/TR/CR through uss-serve", "lineage": ["uss.pt"]},
        "seed": 0,
    }
