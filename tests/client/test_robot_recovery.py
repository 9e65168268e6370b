"""`uss-robot` when the link or the server fails mid-run, against real `uss-serve` processes on loopback: a cut
link is resumed, a stalled server makes the watchdog stop the robot at its deadline, a killed server stops
it at once and the session is re-created on the next server from the stored first frame and prompt.

The robot reaches the server through a small TCP relay that the tests can cut or point at another server.
"""

import json
import signal
import socket
import threading
import time

import numpy as np
import pytest
from PIL import Image
from server_harness import ServerProcess, model_config, model_file
from uss_client.robot import main

HW = (96, 128)
DEADLINE = 0.3  # seconds, uss-robot's default
# Scheduling slack for the watchdog's thread on a loaded 2-core machine: it checks every 20 ms, but a
# thread can wait longer than that for a core. The tests below assert the stop came within the deadline
# plus this, and never before the command expired.
SLACK = 0.15


class Relay:
    """Forwards TCP connections from a loopback port to `target`; `cut()` breaks the live ones."""

    def __init__(self, target_port: int) -> None:
        self.target = target_port
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.pairs: list[tuple[socket.socket, socket.socket]] = []
        self.lock = threading.Lock()
        threading.Thread(target=self._accept, daemon=True).start()

    @property
    def ws(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self.listener.accept()
            except OSError:
                return
            try:
                upstream = socket.create_connection(("127.0.0.1", self.target), timeout=2)
            except OSError:  # the server is down: the robot sees a failed handshake and retries
                client.close()
                continue
            upstream.settimeout(None)
            for s in (client, upstream):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self.lock:
                self.pairs.append((client, upstream))
            threading.Thread(target=self._pump, args=(client, upstream), daemon=True).start()
            threading.Thread(target=self._pump, args=(upstream, client), daemon=True).start()

    @staticmethod
    def _pump(src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                dst.sendall(data)
        except OSError:
            pass
        for s in (src, dst):
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def cut(self) -> None:
        with self.lock:
            pairs, self.pairs = self.pairs, []
        for pair in pairs:
            for s in pair:
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass

    def close(self) -> None:
        self.cut()
        self.listener.close()


@pytest.fixture(scope="module")
def image_args(tmp_path_factory):
    """One folder of 20 PNG frames per view (looped by the runs)."""
    root = tmp_path_factory.mktemp("frames")
    args = []
    rng = np.random.default_rng(0)
    for v in range(model_config(model_file()).views):
        folder = root / f"view{v}"
        folder.mkdir()
        for i in range(20):
            coarse = rng.integers(0, 256, (HW[0] // 8 + 1, HW[1] // 8 + 1, 3), dtype=np.uint8)
            Image.fromarray(coarse).resize((HW[1], HW[0]), Image.BILINEAR).save(folder / f"{i:03d}.png")
        args += ["--input", str(folder)]
    return ["--source", "images", "--loop", *args]


def read_log(path):
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.endswith("}")]


def results(records):
    return [r for r in records if r["kind"] == "step" and r["outcome"] == "result"]


def events(records, kind):
    return [r for r in records if r["kind"] == "event" and r["event"] == kind]


def when(log, predicate, action, timeout=60.0):
    """Run `action` in a thread once the log satisfies `predicate` (polled)."""

    def watch() -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if predicate(read_log(log)):
                action()
                return
            time.sleep(0.02)

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    return thread


def run_robot(url, image_args, log, steps, *extra):
    flags = f"--point 64,48 --steps {steps} --rate 20 --print-every 0 --reply-timeout 5".split()  # extra may override
    return main(["--server", url, *image_args, *flags, "--log-file", str(log), *extra])


def test_cut_link_is_resumed_with_the_same_session(server, image_args, tmp_path):
    relay = Relay(server.port)
    log = tmp_path / "log.jsonl"
    try:
        watcher = when(log, lambda r: len(results(r)) >= 4, relay.cut)
        assert run_robot(relay.ws, image_args, log, 12) == 0
        watcher.join(1)
    finally:
        relay.close()
    records = read_log(log)
    assert events(records, "link_down") and events(records, "resumed") and events(records, "reconnected")
    assert not events(records, "recreated")
    steps = results(records)
    assert len({r["session"] for r in steps}) == 1 and len(steps) >= 8
    seqs = [r["seq"] for r in steps]
    assert seqs == sorted(set(seqs))  # the session's seq kept increasing across the reconnect
    assert {r["epoch"] for r in steps} == {0}
    stop = next(r for r in events(records, "watchdog") if r["reason"].startswith("link down"))
    assert stop["t"] > steps[3]["t"]


# A held-out simulated episode whose target the embedded default follows (tests/server/test_default_model.py), so
# that the robot is moving when the server stalls.
SIM_FOLLOWING = "--source sim --controller sim --sim-split stt --sim-seed 1000007 --sim-prompt box".split()


def test_stalled_server_stops_the_robot_at_the_deadline(server, tmp_path):
    log = tmp_path / "log.jsonl"
    stalled = {}

    def stall() -> None:
        stalled["at"] = time.monotonic()
        server.proc.send_signal(signal.SIGSTOP)  # the link stays up, the replies stop
        time.sleep(1.5)
        stalled["resumed"] = time.monotonic()
        server.proc.send_signal(signal.SIGCONT)

    watcher = when(log, lambda r: len(results(r)) >= 3, stall)
    try:
        flags = "--steps 10 --rate 20 --print-every 0 --reply-timeout 0.5".split()
        assert main(["--server", server.ws, *SIM_FOLLOWING, *flags, "--log-file", str(log)]) == 0
    finally:
        watcher.join(5)
        server.proc.send_signal(signal.SIGCONT)
    records = read_log(log)
    # The last command executed before the server came back, and the stop that followed it.
    last = [r for r in results(records) if r["told"] is not None and r["t"] < stalled["resumed"]][-1]
    assert any(last["told"]), "the stall must catch the robot moving for the deadline to matter"
    stop = next(r for r in events(records, "watchdog") if r["reason"] == "deadline" and r["t"] >= last["t"])
    # last_fresh: capture time of the last executed command's frames + the deadline
    assert stop["last_fresh"] <= stop["at"] <= stop["last_fresh"] + SLACK, stop
    assert stop["at"] <= max(stalled["at"], last["t"]) + DEADLINE + SLACK < stalled["resumed"]
    assert any(r["outcome"] == "timeout" for r in records if r["kind"] == "step")
    after = [r for r in results(records) if r["t"] > stalled["resumed"]]
    assert after and all(r["session"] == results(records)[0]["session"] for r in after)  # the run went on


def test_killed_server_stops_the_robot_then_the_session_is_recreated(server, image_args, tmp_path):
    log = tmp_path / "log.jsonl"
    first = ServerProcess()
    first.__enter__()
    relay = Relay(first.port)
    killed = {}

    def kill() -> None:
        killed["at"] = time.monotonic()
        first.proc.kill()
        first.proc.wait()
        relay.target = server.port  # the robot's next connection reaches another server: its session is not there

    try:
        watcher = when(log, lambda r: len(results(r)) >= 4, kill)
        assert run_robot(relay.ws, image_args, log, 14) == 0
        watcher.join(1)
    finally:
        relay.close()
        first.stop()
    records = read_log(log)
    stops = [r for r in events(records, "watchdog") if r["t"] > killed["at"]]
    assert stops[0]["at"] - killed["at"] <= DEADLINE + SLACK  # stopped within the deadline (or sooner)
    link = next(r for r in stops if r["reason"].startswith("link down"))  # and told why: the link is gone
    assert link["at"] - killed["at"] <= DEADLINE + SLACK
    (recreated,) = events(records, "recreated")
    assert "stored first frame and prompt" in recreated["message"]
    steps = results(records)
    before = [r for r in steps if r["t"] < killed["at"]]
    after = [r for r in steps if r["t"] > recreated["t"]]
    assert before and after and {r["session"] for r in before}.isdisjoint({r["session"] for r in after})
    summary = next(r for r in records if r["kind"] == "summary")
    assert summary["recreated"] == 1 and summary["reconnects"] == 1
