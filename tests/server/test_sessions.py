"""Session semantics against a real `uss-serve` process: resume after a dropped connection, stale epochs,
latest-frame-wins, isolation of concurrent sessions (alone and batched), idle expiry."""

import threading
import time

import httpx
from server_harness import (
    Reference,
    ServerProcess,
    WsClient,
    assert_result_matches,
    http_post,
    make_frames,
    metric_sample,
)
from uss_client import protocol as P

HW = (96, 128)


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
    assert metric_sample(metrics, "uss_frames_dropped_total") >= len(dropped)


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
    assert metric_sample(text, "uss_batch_size_sum") > metric_sample(
        text, "uss_batch_size_count"
    )  # some calls held > 1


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


def test_idle_sessions_expire(views):
    with ServerProcess("--session-idle-timeout", "0.5") as srv, WsClient(srv) as ws:
        start = _start(ws, views)
        time.sleep(2.0)
        err = ws.request(P.step_message(_frames(views, 1), 0.1, 1, 0))
        assert err["type"] == P.ERROR and err["code"] == "session_expired"
        with WsClient(srv) as again:
            assert again.request(P.resume_message(start["session_id"], start["secret"]))["code"] == "session_expired"
        assert metric_sample(httpx.get(srv.http + "/metrics").text, "uss_sessions_expired_total") == 1
