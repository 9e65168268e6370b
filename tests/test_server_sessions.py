"""Session semantics against a real `uss-serve` process: resume after a dropped connection, stale epochs,
latest-frame-wins, isolation of concurrent sessions, idle expiry, health, readiness and metrics."""

import threading
import time

import httpx
import pytest
from server_harness import (
    Reference,
    ServerProcess,
    WsClient,
    assert_result_matches,
    http_post,
    make_frames,
    model_config,
    model_file,
    model_metadata,
)
from uss_client import protocol as P

HW = (96, 128)


@pytest.fixture(scope="module")
def server():
    with ServerProcess() as srv:
        yield srv


@pytest.fixture(scope="module")
def views():
    return model_config(model_file()).views


def _frames(views: int, seed: int) -> list:
    return make_frames(views, seed, HW, jpeg_views=(0,))


def _start(ws: WsClient, views: int, prompt=None, seed: int = 0) -> dict:
    reply = ws.request(P.start_message(prompt or P.box_prompt(20, 10, 90, 80), _frames(views, seed), 0.0))
    assert reply["type"] == P.SESSION, reply
    return reply


def test_reconnect_and_resume_continues_the_session(server, views):
    ref = Reference()
    prompt = P.point_prompt(64, 48)
    ws = WsClient(server)
    start = _start(ws, views, prompt, seed=1)
    assert_result_matches(start["result"], ref.open(prompt, _frames(views, 1), 0.0))
    for i in (1, 2):
        assert_result_matches(
            ws.request(P.step_message(_frames(views, 1 + i), 0.1 * i, i, 0)), ref.step(_frames(views, 1 + i), 0.1 * i)
        )
    ws.close()  # the connection drops without a close message: the session must survive

    with WsClient(server) as ws2:
        wrong = ws2.request(P.resume_message(start["session_id"], "not-the-secret"))
        assert wrong["type"] == P.ERROR and wrong["code"] == "unknown_session"
        resumed = ws2.request(P.resume_message(start["session_id"], start["secret"], request_id=7))
        assert resumed == {
            "type": P.RESUMED,
            "session_id": start["session_id"],
            "epoch": 0,
            "seq": 2,
            "timestamp": 0.2,
            "dropped": 0,
            "id": 7,
        }
        got = ws2.request(P.step_message(_frames(views, 4), 0.3, 3, 0))
        assert_result_matches(got, ref.step(_frames(views, 4), 0.3))  # memory carried over the reconnect


def test_resume_elsewhere_takes_the_session(server, views):
    with WsClient(server) as a, WsClient(server) as b:
        start = _start(a, views)
        assert b.request(P.resume_message(start["session_id"], start["secret"]))["type"] == P.RESUMED
        err = a.request(P.step_message(_frames(views, 1), 0.1, 1, 0))
        assert err["type"] == P.ERROR and err["code"] == "session_taken"
        assert b.request(P.step_message(_frames(views, 1), 0.1, 1, 0))["type"] == P.RESULT


def test_late_frames_of_an_old_epoch_are_refused(server, views):
    with WsClient(server) as ws:
        start = _start(ws, views)
        assert ws.request(P.step_message(_frames(views, 1), 0.1, 1, 0))["type"] == P.RESULT
        assert ws.request(P.reset_message())["epoch"] == 1
        stale = ws.request(P.step_message(_frames(views, 2), 0.2, 2, 0))
        assert stale["type"] == P.ERROR and stale["code"] == "stale_epoch" and stale["seq"] == 2
        assert "epoch 0" in stale["message"] and "epoch 1" in stale["message"]
        assert ws.request(P.step_message(_frames(views, 2), 0.2, 1, 1))["type"] == P.RESULT  # connection still open
        reprompt = ws.request(P.prompt_message(P.text_prompt("the tall man"), _frames(views, 3), 0.3))
        assert reprompt["type"] == P.PROMPTED and reprompt["epoch"] == 2
        assert ws.request(P.step_message(_frames(views, 4), 0.4, 2, 1))["code"] == "stale_epoch"
        assert ws.request(P.step_message(_frames(views, 4), 0.4, 1, 2))["type"] == P.RESULT
        # order within an epoch: seq must grow
        assert ws.request(P.step_message(_frames(views, 5), 0.5, 1, 2))["code"] == "out_of_order"

    with httpx.Client(base_url=server.http, timeout=60) as client:
        path = f"{P.HTTP_SESSIONS}/{start['session_id']}"
        status, err = http_post(
            client, path + "/step", P.step_message(_frames(views, 6), 0.6, 9, 0), secret=start["secret"]
        )
        assert (status, err["code"]) == (409, "stale_epoch")


def test_latest_frame_wins(server, views):
    """A burst of steps: the one running finishes, queued ones are replaced by the newest and reported dropped."""
    ref = Reference()
    prompt = P.box_prompt(10, 10, 100, 90)
    burst = 8
    with WsClient(server) as ws:
        assert_result_matches(_start(ws, views, prompt, seed=9)["result"], ref.open(prompt, _frames(views, 9), 0.0))
        for i in range(1, burst + 1):
            ws.send(P.step_message(_frames(views, 10 + i), 0.1 * i, i, 0, request_id=f"r{i}"))
        replies = [ws.recv() for _ in range(burst)]
    by_seq = {r["seq"]: r for r in replies}
    assert sorted(by_seq) == list(range(1, burst + 1))  # one reply per step, nothing lost or doubled
    dropped = [s for s, r in by_seq.items() if r["type"] == P.DROPPED]
    stepped = [s for s, r in by_seq.items() if r["type"] == P.RESULT]
    assert all(by_seq[s]["id"] == f"r{s}" for s in by_seq)
    assert burst in stepped and dropped, (stepped, dropped)  # the newest always runs; the burst outran inference
    assert [r["seq"] for r in replies if r["type"] == P.RESULT] == sorted(stepped)
    assert by_seq[burst]["dropped"] == len(dropped)
    for s in sorted(stepped):  # the memory holds exactly the frames that were stepped
        assert_result_matches(by_seq[s], ref.step(_frames(views, 10 + s), 0.1 * s))
    metrics = httpx.get(server.http + "/metrics").text
    assert _metric(metrics, "uss_frames_dropped_total") >= len(dropped)


def _run_robots(server: ServerProcess, views: int) -> None:
    """Three robots step at once (one resets midway); each must get exactly its own reference's results."""
    prompts = [
        P.text_prompt("the person with a red backpack"),
        P.box_prompt(5, 5, 60, 60, view=views - 1),
        P.point_prompt(100, 20),
    ]
    failures: list[BaseException] = []

    def robot(k: int) -> None:
        try:
            ref = Reference()
            with WsClient(server) as ws:
                start = _start(ws, views, prompts[k], seed=100 * k)
                assert_result_matches(start["result"], ref.open(prompts[k], _frames(views, 100 * k), 0.0))
                epoch, seq = 0, 0
                for i in range(1, 5):
                    if k == 1 and i == 3:
                        epoch = ws.request(P.reset_message())["epoch"]
                        ref.reset()
                        seq = 0
                    seq += 1
                    frames = _frames(views, 100 * k + i)
                    got = ws.request(P.step_message(frames, 0.1 * i, seq, epoch))
                    assert_result_matches(got, ref.step(frames, 0.1 * i))
        except BaseException as exc:  # noqa: BLE001 - re-raised in the main thread
            failures.append(exc)

    threads = [threading.Thread(target=robot, args=(k,)) for k in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not failures, failures


def test_concurrent_sessions_are_isolated(server, views):
    _run_robots(server, views)


def test_batched_steps_match_reference(views):
    """--batch-max 3: sessions waiting together are stepped in one graph call, with the same results as alone.

    Each round sends one step per session back to back: the first runs at once, the other two arrive within a
    millisecond while it runs, and the worker takes them together."""
    prompts = [P.text_prompt("a child"), P.box_prompt(5, 5, 60, 60), P.point_prompt(100, 20)]
    with ServerProcess("--batch-max", "3") as srv:
        clients = [WsClient(srv) for _ in prompts]
        refs = [Reference() for _ in prompts]
        for k, (ws, ref) in enumerate(zip(clients, refs, strict=True)):
            assert_result_matches(
                _start(ws, views, prompts[k], seed=k)["result"], ref.open(prompts[k], _frames(views, k), 0.0)
            )
        for i in range(1, 4):
            for k, ws in enumerate(clients):
                ws.send(P.step_message(_frames(views, 10 * k + i), 0.1 * i, i, 0))
            for k, (ws, ref) in enumerate(zip(clients, refs, strict=True)):
                assert_result_matches(ws.recv(), ref.step(_frames(views, 10 * k + i), 0.1 * i))
        for ws in clients:
            ws.close()
        text = httpx.get(srv.http + "/metrics").text
    assert _metric(text, "uss_batch_size_sum") > _metric(text, "uss_batch_size_count")  # some calls held > 1


def test_one_session_cannot_reach_another(server, views):
    with WsClient(server) as a, WsClient(server) as b:
        sa, sb = _start(a, views), _start(b, views)
    with httpx.Client(base_url=server.http, timeout=60) as client:
        path = f"{P.HTTP_SESSIONS}/{sa['session_id']}"
        for secret in (sb["secret"], "", "x" * 32):
            status, err = http_post(client, path + "/reset", secret=secret)
            assert (status, err["code"]) == (404, "unknown_session")
        status, ok = http_post(client, path + "/reset", secret=sa["secret"])
        assert (status, ok) == (200, {"type": "reset", "epoch": 1})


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
        assert _metric(text, "uss_step_phase_seconds_count", f'phase="{phase}"') >= 1
    assert _metric(text, "uss_errors_total", 'code="bad_field"') >= 1
    assert _metric(text, "uss_requests_total", 'transport="ws",type="step"') >= 1
    assert _metric(text, "uss_sessions") >= 1 and _metric(text, "uss_ready") == 1
    assert "uss_queue_depth" in text
    assert ("UNTRAINED" in server.ready_line) is untrained and "loopback only" in server.ready_line
    assert untrained or "trained weights from" in server.ready_line


def test_idle_sessions_expire(views):
    with ServerProcess("--session-idle-timeout", "0.5") as srv, WsClient(srv) as ws:
        start = _start(ws, views)
        time.sleep(2.0)
        err = ws.request(P.step_message(_frames(views, 1), 0.1, 1, 0))
        assert err["type"] == P.ERROR and err["code"] == "session_expired"
        with WsClient(srv) as again:
            assert again.request(P.resume_message(start["session_id"], start["secret"]))["code"] == "session_expired"
        assert _metric(httpx.get(srv.http + "/metrics").text, "uss_sessions_expired_total") == 1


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


def _metric(text: str, name: str, labels: str = "") -> float:
    """The value of one sample in Prometheus text (labels: the exact inside of {...}, or a prefix of it)."""
    for line in text.splitlines():
        if line.startswith("#"):
            continue
        head, _, value = line.rpartition(" ")
        if head == name or (head.startswith(name + "{") and labels in head):
            if not labels or labels in head:
                return float(value)
    raise AssertionError(f"no sample {name}{{{labels}}} in the metrics")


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
