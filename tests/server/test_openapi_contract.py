"""The HTTP contract: /openapi.json describes every route as it behaves, checked by Schemathesis (from PyPI,
with the repository's schemathesis.toml) against a real `uss-serve`, and the rules it rests on checked directly:
400 for a body that breaks the schema, 422 for one that fits it but cannot be served, `Allow` on every 405."""

import shutil
import subprocess
import sys
from pathlib import Path

import httpx
import pytest
from server_harness import ServerProcess, make_frames
from uss_client import protocol as P

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def server():
    with ServerProcess() as srv:
        yield srv


def _json_frames(views: int) -> list:
    return [f.tolist() for f in make_frames(views, 0, (6, 8))]


def test_schemathesis_finds_no_failure():
    exe = shutil.which("schemathesis") or str(Path(sys.executable).with_name("schemathesis"))
    # Its own server with the default settings: the sessions its cases open (up to --max-sessions) stay there.
    with ServerProcess() as server:
        # The seed fixes the cases, so a run that passes once passes again; --checks all is every check it has.
        cmd = [exe, "run", f"{server.http}/openapi.json", "--checks", "all", "--seed", "1", "--no-color"]
        done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=540)
    summary = done.stdout[done.stdout.find("SUMMARY") :]
    assert done.returncode == 0, done.stdout[-6000:] + done.stderr[-2000:]
    assert "failure" not in summary and "error" not in summary.lower().replace("errors:", ""), summary
    assert "Tested: 9" in summary, summary  # every route, not a document that lost some


def test_the_document_states_bodies_headers_and_content_types(server):
    doc = httpx.get(f"{server.http}/openapi.json").json()
    ops = {(path, method): op for path, methods in doc["paths"].items() for method, op in methods.items()}
    for (path, method), op in ops.items():
        if method in ("post", "delete"):
            assert set(op["requestBody"]["content"]) == {"application/json", P.MSGPACK}, path
        if "{session_id}" in path:
            (secret,) = [p for p in op["parameters"] if p["in"] == "header"]
            assert secret["name"] == P.SECRET_HEADER and secret["required"], path
        for status, reply in op["responses"].items():
            if status.startswith(("4", "5")):
                assert reply["content"]["application/json"]["schema"] == {"$ref": "#/components/schemas/Error"}
    start = doc["components"]["schemas"]["Start"]
    assert set(start["required"]) == {P.F_PROMPT, P.F_FRAMES, P.F_TIMESTAMP}
    metrics = httpx.get(f"{server.http}/metrics")
    documented = ops[("/metrics", "get")]["responses"]["200"]["content"]
    assert metrics.headers["content-type"].split(";")[0] in documented


def test_a_405_names_the_allowed_methods(server):
    for method, path, allowed in (
        ("TRACE", "/v2/health/live", {"GET"}),
        ("PUT", P.HTTP_SESSIONS, {"POST"}),
        ("GET", P.HTTP_SESSIONS + "/abc", {"DELETE"}),
    ):
        r = httpx.request(method, server.http + path)
        assert r.status_code == 405 and r.json()["code"] == "method_not_allowed", (method, path)
        assert {m.strip() for m in r.headers["allow"].split(",")} == allowed, (method, path)


def test_schema_breaks_are_400_and_unservable_requests_422(server, views):
    frames = _json_frames(views)

    def start(**change) -> httpx.Response:
        body = {"prompt": {"type": "text", "text": "a man"}, "frames": frames, "timestamp": 1.0, **change}
        return httpx.post(f"{server.http}{P.HTTP_SESSIONS}", json=body, timeout=60)

    assert start().status_code == 201
    assert start(prompt={"type": "box", "box": [0, 0, 4, 4], "view": 0.0}).status_code == 201  # JSON: 0.0 is 0
    ragged = [frames[0][:-1] + [frames[0][-1][:-1]], *frames[1:]]
    for change, status, code in (
        ({"frames": ragged}, 422, "bad_shape"),  # fits the schema; JSON Schema cannot say "rows of equal length"
        ({"prompt": {"type": "box", "box": [0, 0, 90, 4]}}, 422, "bad_box"),  # off the 8 x 6 frame
        ({"prompt": {"type": "text", "text": "red " * 40}}, 422, "bad_text"),  # over the token budget
        ({"frames": [[[[True, 0, 0]]]] * views}, 400, "bad_field"),  # numpy would have read True as 1
        ({"frames": [[[[7.5, 0, 0]]]] * views}, 400, "bad_field"),  # or 7.5 as 7
        ({"seq": 2**64}, 400, "bad_field"),  # no wider than msgpack's integers
        ({"timestamp": "now"}, 400, "bad_field"),
        ({"prompt": {"type": "scribble"}}, 400, "bad_field"),
    ):
        r = start(**change)
        assert (r.status_code, r.json()["code"]) == (status, code), (change, r.json())
