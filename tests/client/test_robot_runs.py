"""`uss-robot` against a real `uss-serve` on loopback: a full run per prompt type from a video (and an image
folder), JPEG vs raw frames, record then replay, and the stop paths (Ctrl-C, a crash inside the loop)."""

import io
import json
import os
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
from PIL import Image, JpegImagePlugin
from server_harness import model_config, model_file
from uss_client import protocol as P
from uss_client.controllers import CommandLimits
from uss_client.recording import read_records
from uss_client.robot import main

HW = (120, 160)  # frame (H, W) pixels
STEPS = 4  # steps after the start
BOX = (40, 20, 110, 100)  # x1, y1, x2, y2 pixels


@pytest.fixture(scope="module")
def views():
    return model_config(model_file()).views


def smooth_frame(seed: int) -> np.ndarray:
    """Smooth random RGB (JPEG keeps it close), as the server tests' frames."""
    rng = np.random.default_rng(seed)
    h, w = HW
    coarse = rng.integers(0, 256, (h // 8 + 1, w // 8 + 1, 3), dtype=np.uint8)
    return np.asarray(Image.fromarray(coarse).resize((w, h), Image.BILINEAR))


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    """A 12-frame lossless video (FFV1 in AVI; MJPG would add a second lossy step to the JPEG comparison)."""
    path = tmp_path_factory.mktemp("video") / "walk.avi"
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 10, (HW[1], HW[0]))
    assert out.isOpened()
    for i in range(12):
        out.write(np.ascontiguousarray(smooth_frame(i)[..., ::-1]))  # OpenCV writes BGR
    out.release()
    return path


def read_log(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def robot(server, views, source_args, prompt_args, log, *extra):
    # a generous reply timeout: on a loaded CI machine a step can take a second; timeouts are tested elsewhere
    flags = f"--steps {STEPS} --rate 50 --print-every 0 --reply-timeout 10".split()
    return main(["--server", server.ws, *source_args, *prompt_args, *flags, "--log-file", str(log), *extra])


def video_args(video, views):
    return ["--source", "video"] + [a for _ in range(views) for a in ("--input", str(video))]


def results(records):
    return [r for r in records if r["kind"] == "step" and r["outcome"] == "result"]


@pytest.mark.parametrize("kind", ["text", "point", "box", "mask"])
def test_full_run_per_prompt_type(server, views, video, tmp_path, kind):
    mask = np.zeros(HW, np.uint8)
    mask[30:100, 50:90] = 255
    Image.fromarray(mask).save(tmp_path / "mask.png")
    prompt = {
        "text": ["--text", "the woman in the blue jacket"],
        "point": ["--point", "70,60", "--view", str(views - 1)],
        "box": ["--box", ",".join(map(str, BOX))],
        "mask": ["--mask", str(tmp_path / "mask.png")],
    }[kind]
    log = tmp_path / "log.jsonl"
    assert robot(server, views, video_args(video, views), prompt, log) == 0
    records = read_log(log)
    opened = [r for r in records if r["kind"] == "event" and r["event"] == "session"]
    assert len(opened) == 1 and f"({kind} prompt" in opened[0]["message"]
    steps = results(records)
    assert [r["seq"] for r in steps] == list(range(STEPS + 1))  # the start frames are step 0
    limits = CommandLimits()
    for r in steps:
        assert np.asarray(r["waypoints"]).shape == (10, 2) and len(r["presence"]) == views
        assert set(r["server_timing"]) >= set(P.TIMING_FIELDS) and r["rtt_ms"] > 0
        if r["told"] is not None:  # executed: the server's velocity within the robot's own limits
            np.testing.assert_allclose(r["told"], limits.clamp(*r["velocity"]), atol=1e-9)
    summary = next(r for r in records if r["kind"] == "summary")
    assert summary["steps"] == {"result": STEPS + 1}
    assert summary["reconnects"] == 0 and summary["recreated"] == 0


def test_image_folder_source_runs_with_intrinsics_and_poses(server, views, tmp_path):
    folders = []
    for v in range(views):
        folder = tmp_path / f"view{v}"
        folder.mkdir()
        for i in range(STEPS + 1):
            Image.fromarray(smooth_frame(10 * v + i)).save(folder / f"{i:04d}.jpg", quality=95)
        folders += ["--input", str(folder)]
    log = tmp_path / "log.jsonl"
    geometry = ["--intrinsics", "80,80,80,60", "--camera-pose", "0,0,1.2,0.5,-0.5,0.5,-0.5"]
    assert robot(server, views, ["--source", "images", *folders, *geometry], ["--point", "80,60"], log) == 0
    assert len(results(read_log(log))) == STEPS + 1


def test_simulator_as_source_and_controller(server, views, tmp_path):
    pytest.importorskip("uss_sim")
    log = tmp_path / "log.jsonl"
    source = ["--source", "sim", "--controller", "sim", "--sim-prompt", "mask", "--sim-size", "96"]
    assert robot(server, views, source, [], log) == 0
    records = read_log(log)
    assert "(mask prompt" in next(r["message"] for r in records if r["kind"] == "event" and r["event"] == "session")
    # one 0.1 s control step of simulated time per frame, whatever the wall clock did
    np.testing.assert_allclose([r["timestamp"] for r in results(records)], np.arange(STEPS + 1) * 0.1, atol=1e-9)


def test_jpeg_and_raw_frames_give_the_same_waypoints(server, views, video, tmp_path):
    runs = {}
    for name, flag in (("raw", ["--raw"]), ("jpeg", ["--jpeg-quality", "95"])):
        log = tmp_path / f"{name}.jsonl"
        assert robot(server, views, video_args(video, views), ["--box", ",".join(map(str, BOX))], log, *flag) == 0
        records = read_log(log)
        opened = next(r for r in records if r["kind"] == "event" and r["event"] == "session")
        assert ("JPEG q95" in opened["message"]) == (name == "jpeg")
        runs[name] = np.array([r["waypoints"] for r in results(records)])  # [steps, m, 2]
    assert runs["raw"].shape == runs["jpeg"].shape == (STEPS + 1, 10, 2)
    # JPEG at q95 moves pixels by a level or two; the waypoints (metres) move by centimetres (the ImageNet
    # trunk's features are finer than a level), and are not equal by accident of the frames being ignored:
    # raw runs on other frames differ by far more.
    diff = np.abs(runs["raw"] - runs["jpeg"]).max()
    assert diff < 0.1, diff
    assert np.abs(runs["raw"][1:] - runs["raw"][:-1]).max() > 5 * diff


def test_views_twice_the_model_input_go_out_with_subsampled_chroma(server, views, tmp_path):
    """The client learns the model's input size from the server and subsamples chroma (4:2:0) where half of
    a frame still covers it; the recording holds the bytes exactly as they went on the wire."""
    side = 2 * model_config(model_file()).image_size
    folder = tmp_path / "views"
    folder.mkdir()
    coarse = np.random.default_rng(7).integers(0, 256, (side // 8, side // 8, 3), dtype=np.uint8)
    for i in range(STEPS + 1):
        Image.fromarray(np.roll(coarse, i, axis=1)).resize((side, side), Image.BILINEAR).save(folder / f"{i:02d}.png")
    record = tmp_path / "run.ussrec"
    source = ["--source", "images"] + [a for _ in range(views) for a in ("--input", str(folder))]
    assert (
        robot(
            server,
            views,
            source,
            ["--point", f"{side // 2},{side // 2}"],
            tmp_path / "log.jsonl",
            "--record",
            str(record),
        )
        == 0
    )
    frames = [f for r in list(read_records(record))[1:] for f in r["frames"]]
    assert len(frames) == (STEPS + 1) * views
    assert {JpegImagePlugin.get_sampling(Image.open(io.BytesIO(f))) for f in frames} == {2}  # 4:2:0


def test_record_then_replay_reproduces_the_replies(server, views, video, tmp_path, capsys):
    record = tmp_path / "run.ussrec"
    log = tmp_path / "log.jsonl"
    rc = robot(server, views, video_args(video, views), ["--text", "the man in red"], log, "--record", str(record))
    assert rc == 0
    records = list(read_records(record))
    assert [r["record"] for r in records] == ["header", "start"] + ["step"] * STEPS
    assert records[0]["metadata"]["views"] == views and records[0]["encoding"].startswith("JPEG")
    assert all(isinstance(f, bytes) for r in records[1:] for f in r["frames"])
    assert "secret" not in records[1]["reply"]  # the session's credential stays out of the file
    capsys.readouterr()

    replay_log = tmp_path / "replay.jsonl"
    rc = main(["--server", server.ws, "--replay", str(record), "--log-file", str(replay_log), "--print-every", "0"])
    assert rc == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["compared"] == STEPS + 1 and report["mismatched"] == 0 and report["sessions"] == 1
    assert max(report["max_abs_diff"].values()) <= 1e-5, report
    replayed = results(read_log(replay_log))
    want = [records[1]["reply"]["result"]] + [r["reply"] for r in records[2:]]
    for got, rec in zip(replayed, want, strict=True):
        np.testing.assert_allclose(got["waypoints"], rec["waypoints"], atol=1e-5)


def test_a_crash_inside_the_loop_stops_the_robot(server, views, tmp_path):
    folders = []
    for v in range(views):
        folder = tmp_path / f"view{v}"
        folder.mkdir()
        for i in range(3):
            Image.fromarray(smooth_frame(i)).save(folder / f"{i:04d}.png")
        (folder / "0003.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")  # the camera hands over garbage
        folders += ["--input", str(folder)]
    log = tmp_path / "log.jsonl"
    rc = robot(server, views, ["--source", "images", *folders], ["--box", ",".join(map(str, BOX))], log)
    assert rc == 2
    records = read_log(log)
    assert len(results(records)) == 3
    stops = [r for r in records if r["kind"] == "event" and r["event"] == "watchdog"]
    assert stops and stops[-1]["reason"] == "close" and stops[-1]["t"] > results(records)[-1]["t"]


def test_ctrl_c_stops_the_robot(server, views, video, tmp_path):
    log = tmp_path / "log.jsonl"
    flags = ["--loop", "--box", ",".join(map(str, BOX)), "--rate", "20", "--print-every", "0", "--log-file", str(log)]
    cmd = [sys.executable, "-m", "uss_client.robot", "--server", server.ws, *video_args(video, views), *flags]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None:
            if log.exists() and len(results(read_log(log))) >= 3:
                break
            time.sleep(0.05)
        assert proc.poll() is None, proc.stderr.read()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 130
    finally:
        if proc.poll() is None:
            proc.kill()
    records = read_log(log)
    events = [r["event"] for r in records if r["kind"] == "event"]
    assert "interrupted" in events
    stop = [r for r in records if r["kind"] == "event" and r["event"] == "watchdog"][-1]
    assert stop["reason"] == "close" and stop["t"] >= results(records)[-1]["t"]


def test_a_target_named_on_the_console_is_recorded_and_replays(server, views, video, tmp_path, capsys):
    """--prompt-from console: the robot waits at zero velocity, the console names a box, the client takes it
    (a record's second start), and the replay reproduces every reply, before and after."""
    import threading

    import httpx

    api = server.http + "/console/api/sessions"
    known = {s["id"] for s in httpx.get(api).json()["sessions"]}
    named = {}

    def operator() -> None:  # what a person on the console does, over its JSON API
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not named:
            mine = [s for s in httpx.get(api).json()["sessions"] if s["id"] not in known and s["steps"] >= 4]
            if mine:
                headers = {"x-uss-console": "1"}
                httpx.post(f"{api}/{mine[0]['id']}/freeze", headers=headers)
                box = {"type": "box", "box": list(map(float, BOX)), "view": 0}
                named.update(httpx.post(f"{api}/{mine[0]['id']}/prompt", json=box, headers=headers).json())
            time.sleep(0.05)

    thread = threading.Thread(target=operator)
    thread.start()
    record, log = tmp_path / "run.ussrec", tmp_path / "log.jsonl"
    flags = ["--steps", "40", "--rate", "20", "--print-every", "0", "--reply-timeout", "10", "--loop"]
    argv = ["--server", server.ws, *video_args(video, views), "--prompt-from", "console", *flags]
    rc = main([*argv, "--log-file", str(log), "--record", str(record)])
    thread.join()
    assert rc == 0 and named["epoch"] == 1, named
    steps = results(read_log(log))
    waiting = [r for r in steps if r["hold"] == P.HOLD_NO_TARGET]
    assert waiting and all(r["told"] == [0.0, 0.0, 0.0] for r in waiting)
    assert steps[-1]["epoch"] == 1 and steps[-1]["hold"] is None
    starts = [r for r in read_records(record) if r["record"] == "start"]
    assert [s["prompt"] for s in starts] == [None, P.box_prompt(*BOX)]
    capsys.readouterr()

    rc = main(["--server", server.ws, "--replay", str(record), "--print-every", "0"])
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc == 0 and report["sessions"] == 2 and report["mismatched"] == 0, report


def test_a_console_prompt_and_a_command_line_prompt_do_not_mix(capsys):
    argv = ["--server", "ws://127.0.0.1:9", "--source", "images", "--input", ".", "--prompt-from", "console"]
    assert main([*argv, "--box", "1,2,3,4"]) == 2
    assert "--prompt-from console takes the target from the console" in capsys.readouterr().err
