"""A fleet on loopback, all real processes: two `uss-serve --replica` behind Debian's HAProxy with the
configuration of `uss_serve.haproxy_config`. New sessions spread over the replicas; every later call on a
session, HTTP or a WebSocket resume, reaches the replica that holds it; a replica killed with SIGKILL loses
no robot: its clients re-create their sessions, through the balancer, on the live one; replaced, and the
other replica drained with SIGTERM, every robot moves to the replacement without losing its link, one on the
HTTP routes too (a draining replica's step replies carry the move notice, and the balancer still sends it its
sessions' calls). The launcher `uss-fleet` starts and stops such a fleet."""

import asyncio
import contextlib
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest
from fleet_harness import HAPROXY, Robots, image_folders
from server_harness import ServerProcess, free_port, http_post, make_frames, model_file
from uss_client import protocol as P
from uss_client.connection import Opening, SessionClient
from uss_client.http_client import HttpSessionClient
from uss_client.protocol import ProtocolError

from uss_serve.haproxy_config import local_replicas, render

ROOT = Path(__file__).resolve().parents[2]
needs_haproxy = pytest.mark.skipif(HAPROXY is None, reason="haproxy is not installed (.ci/run installs it)")


def test_the_shipped_configuration_is_the_rendered_one_and_haproxy_takes_it():
    shipped = ROOT / "deploy" / "haproxy.cfg"
    assert shipped.read_text() == render(local_replicas(2, 8001))
    if HAPROXY is not None:
        done = subprocess.run([HAPROXY, "-c", "-f", str(shipped)], capture_output=True, text=True)
        assert done.returncode == 0, done.stdout + done.stderr


def _opening(views: int, seed: int) -> Opening:
    return Opening(P.point_prompt(40, 30), make_frames(views, seed, (60, 80)), 0.0)


@needs_haproxy
def test_sessions_spread_and_every_later_call_reaches_their_replica(fleet, views):
    lb, _ = fleet

    async def go() -> list[tuple[str, str]]:
        clients = [SessionClient(lb.http) for _ in range(4)]
        for i, c in enumerate(clients):  # one after another: leastconn sees the open WebSockets
            await c.open(_opening(views, i))
        ids = [(c.session_id, c.secret) for c in clients]
        for i, c in enumerate(clients):  # a resume through the balancer finds the session where it lives
            await c._ws.close()
            await asyncio.sleep(0.05)
            outcome = await c.step(make_frames(views, 10 + i, (60, 80)), 1.0)
            assert outcome.kind == "recovered" and c.recreated == 0, outcome
            assert (await c.step(make_frames(views, 20 + i, (60, 80)), 2.0)).kind == "result"
        for c in clients:
            await c.close()
        return ids

    ids = asyncio.run(go())
    assert {sid.split("-")[0] for sid, _ in ids} == {"r1", "r2"}  # both replicas took new sessions

    with httpx.Client(base_url=lb.http, timeout=60) as client:
        status, reply = http_post(client, P.HTTP_SESSIONS, P.start_message(P.point_prompt(40, 30), _frames(views), 0))
        assert status == 201
        sid, secret = reply["session_id"], reply["secret"]
        for seq in range(1, 7):  # on the other replica each of these would be unknown_session
            status, reply = http_post(
                client, f"{P.HTTP_SESSIONS}/{sid}/step", P.step_message(_frames(views), seq, seq, 0), secret=secret
            )
            assert (status, reply["type"]) == (200, "result"), reply


def _frames(views):
    return make_frames(views, 0, (60, 80))


def _kill_r1_under_robots(fleet, views, tmp_path, seconds: float, count: int = 6) -> tuple[Robots, float]:
    """`count` robots streaming at 10 Hz through the balancer for `seconds`; replica r1 killed with SIGKILL once
    all stream. Returns (the robots, when r1 was killed)."""
    lb, servers = fleet
    robots = Robots(f"ws://127.0.0.1:{lb.port}", count, image_folders(tmp_path / "frames", views), tmp_path, seconds)
    robots.start().wait_streaming()
    killed_at = time.monotonic()
    servers["r1"].proc.kill()
    servers["r1"].proc.wait()
    return robots, killed_at


def killed_replica_run(fleet, views, tmp_path, seconds: float = 10.0, count: int = 6):
    """Replica r1 killed under `count` robots. Returns (when it was killed, the robots' runs)."""
    robots, killed_at = _kill_r1_under_robots(fleet, views, tmp_path, seconds, count)
    assert robots.join(seconds + 60) == [0] * count  # every robot ran to its end: none was lost
    return killed_at, robots.runs()


@needs_haproxy
def test_a_killed_replica_loses_no_robot(fleet, views, tmp_path):
    killed_at, runs = killed_replica_run(fleet, views, tmp_path)
    on_killed = [run for run in runs if run.replica_at(killed_at) == "r1"]
    on_live = [run for run in runs if run.replica_at(killed_at) == "r2"]
    assert on_killed and on_live and len(on_killed) + len(on_live) == 6
    for run in on_killed:
        # the robot stops on the link's loss (a loaded machine may also miss deadlines around the kill, and
        # those stops are the watchdog's too)
        stops = [e["reason"] for e in run.events("watchdog") if e["t"] > killed_at]
        assert any(reason.startswith("link down") for reason in stops), stops
        (recreated,) = run.events("recreated")
        assert "stored first frame and prompt" in recreated["message"]  # the same target
        # Tracking again on the live replica, and never back: a reply r1 sent just before it died may still
        # arrive after the kill, before the first of r2's.
        after = [r["session"].split("-")[0] for r in run.results() if r["t"] > killed_at]
        assert "r2" in after and "r1" not in after[after.index("r2") :], after
        assert run.summary()["recreated"] == 1
    for run in on_live:  # the other replica's robots never noticed
        assert run.summary()["recreated"] == 0 and run.summary()["reconnects"] == 0
        assert not [e for e in run.events("watchdog") if e["reason"].startswith("link down")]


class HttpRobot(threading.Thread):
    """A robot on the HTTP routes (`HttpSessionClient`), stepping at 10 Hz through the balancer until stopped;
    keeps (time, session id) of every reply and the errors."""

    def __init__(self, url: str, views: int) -> None:
        super().__init__(daemon=True)
        self.client = HttpSessionClient(url, timeout=5)
        self.views = views
        self.replies: list[tuple[float, str]] = []
        self.errors: list[str] = []
        self.stop = threading.Event()
        o = _opening(views, 99)
        self.client.start(o.prompt, o.frames, o.timestamp)

    def run(self) -> None:
        t = 0.0
        while not self.stop.wait(0.1):
            t += 0.1
            try:
                self.client.step(_frames(self.views), t)
                self.replies.append((time.monotonic(), self.client.session_id))
            except (ProtocolError, OSError) as err:
                self.errors.append(repr(err))


def rolling_run(fleet, views, tmp_path, stack, seconds: float = 40.0, count: int = 6):
    """The killed-replica run, then the replica replaced on its port and the other one drained with SIGTERM,
    with one more robot on the HTTP routes, started on r2 when it was the only replica. Returns (when r1 was
    killed, when r2 was told to drain, the robots' runs, r2's exit code, the HTTP robot)."""
    lb, servers = fleet
    robots, killed_at = _kill_r1_under_robots(fleet, views, tmp_path, seconds, count)
    http_robot = HttpRobot(lb.http, views)
    http_robot.start()
    stack.callback(http_robot.stop.set)
    stack.enter_context(ServerProcess("--replica", "r1", "--port", str(servers["r1"].port)))
    time.sleep(1.5)  # the balancer's health check has seen it (every 500 ms, up after one success)
    drained_at = time.monotonic()
    servers["r2"].proc.terminate()  # SIGTERM: drain
    exit_code = servers["r2"].wait(timeout=60)
    assert robots.join(seconds + 60) == [0] * count  # every robot ran to its end: none was lost
    http_robot.stop.set()
    http_robot.join(10)
    return killed_at, drained_at, robots.runs(), exit_code, http_robot


@needs_haproxy
def test_a_drained_replica_moves_its_robots_without_stopping_them(fleet, views, tmp_path):
    with contextlib.ExitStack() as stack:
        killed_at, drained_at, runs, exit_code, http_robot = rolling_run(fleet, views, tmp_path, stack)
    assert exit_code in (0, -signal.SIGTERM)  # it exited by itself once its clients had gone
    # The HTTP robot was told to move in a step reply, opened its session on the replacement and went on there.
    moved = (http_robot.client.moves, http_robot.client.move_error, http_robot.errors[-3:])
    assert http_robot.client.moves == 1 and not http_robot.errors, moved
    # It did not wait out its drain timeout: the HTTP session was moved and closed, as the WebSockets were.
    assert any("drained: every client has moved" in line for line in fleet[1]["r2"].lines), fleet[1]["r2"].lines[-20:]
    assert http_robot.replies[0][1].startswith("r2-") and http_robot.replies[-1][1].startswith("r1-")
    drained = [run for run in runs if run.replica_at(drained_at) == "r2"]
    assert len(drained) == 6  # after the kill every robot was on r2
    for run in drained:
        (moved,) = run.events("moved")
        assert moved["t"] > drained_at and run.summary()["moves"] == 1
        after = [r for r in run.results() if r["t"] > moved["t"]]
        assert after and all(r["session"].startswith("r1-") for r in after)  # tracking on the replacement
        # Moved, not lost: the link to the draining replica never dropped under the robot.
        assert not [e for e in run.events("watchdog") if e["t"] > drained_at and e["reason"].startswith("link")]
        assert not [e for e in run.events("link_down") if e["t"] > drained_at]


@needs_haproxy
def test_a_draining_replica_still_serves_its_http_sessions_and_tells_them_to_move(fleet, views):
    lb, servers = fleet
    clients = [HttpSessionClient(lb.http, timeout=10, follow_moves=False) for _ in range(2)]
    for i, c in enumerate(clients):  # leastconn spreads them over the two replicas
        o = _opening(views, i)
        c.start(o.prompt, o.frames, o.timestamp)
    (on_r2,) = [c for c in clients if c.session_id.startswith("r2-")]
    servers["r2"].proc.terminate()  # SIGTERM: drain
    t = 1.0
    end = time.monotonic() + 1.5  # the balancer's health check then finds r2 not ready (every 500 ms, 2 failures)
    while time.monotonic() < end:  # a robot stepping at 5 Hz, told to move and not moving
        on_r2.step(_frames(views), t)
        t += 0.2
        time.sleep(0.2)
    # The session's calls still reach r2, whose step replies say where it stands: draining, move elsewhere.
    reply = on_r2.step(_frames(views), t)
    assert reply[P.F_TYPE] == P.RESULT and reply[P.R_MOVE]["reason"] == "draining", reply
    assert 0 < reply[P.R_MOVE]["deadline_s"] < 10
    assert servers["r2"].proc.poll() is None  # it waits for its HTTP session, as for a connected client
    on_r2.close()
    assert servers["r2"].wait(timeout=30) in (0, -signal.SIGTERM)
    assert any("drained: every client has moved" in line for line in servers["r2"].lines), servers["r2"].lines[-5:]
    for c in clients:
        c.close()


@needs_haproxy
def test_the_launcher_starts_a_fleet_and_stops_it(views, tmp_path):
    port, base = free_port(), free_port()
    cmd = [sys.executable, "-m", "uss_serve.fleet", "--replicas", "2", "--port", str(port), "--base-port", str(base)]
    cmd += ["--logs", str(tmp_path), "--", "--threads", "1", "--model", str(model_file())]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        line = proc.stdout.readline()
        assert line.startswith("uss-fleet ready: 2 replicas"), line + proc.stdout.read()
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60) as client:
            status, reply = http_post(
                client, P.HTTP_SESSIONS, P.start_message(P.point_prompt(40, 30), _frames(views), 0)
            )
            assert status == 201 and reply["session_id"].split("-")[0] in ("r1", "r2")
        assert (tmp_path / "haproxy.cfg").read_text() == render(local_replicas(2, base), f"127.0.0.1:{port}")
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 0
