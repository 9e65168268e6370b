"""uss-robot's parts without a server: watchdog (fake clock), limits, prompts and masks, sources, JPEG, records."""

import io

import cv2
import numpy as np
import pytest
from PIL import Image
from uss_client import plugins
from uss_client import protocol as P
from uss_client import robot as robot_cli
from uss_client.connection import Backoff, stream_url
from uss_client.controllers import CommandLimits, LogController
from uss_client.jpeg import FrameEncoder, JpegEncoder
from uss_client.prompting import build_prompt, check_prompt, read_mask
from uss_client.recording import MAGIC, Recorder, RecordError, read_records
from uss_client.sources import EndOfStream, ImageFolderSource, VideoSource
from uss_client.watchdog import Watchdog

# --- watchdog -------------------------------------------------------------------------------------------------


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def _watchdog(deadline=0.3):
    clock, controller = FakeClock(), LogController(echo=False)
    return Watchdog(controller, CommandLimits(), deadline, clock=clock), controller, clock


def test_watchdog_executes_fresh_commands_and_stops_exactly_after_the_deadline():
    dog, ctl, clock = _watchdog(deadline=0.3)
    assert dog.feed(0.5, 0.1, 0.2, captured=clock.now) == (0.5, 0.1, 0.2)
    dog.check()
    assert [c[1:] for c in ctl.history] == [(0.5, 0.1, 0.2)]
    clock.now += 0.3  # exactly at the deadline: still valid
    dog.check()
    assert len(ctl.history) == 1 and not dog.stops
    clock.now += 1e-6  # past it: stop, once
    dog.check()
    dog.check()
    assert ctl.history[-1][1:] == (0.0, 0.0, 0.0) and len(ctl.history) == 2
    assert [s.reason for s in dog.stops] == ["deadline"]
    assert dog.stops[0].last_fresh == pytest.approx(100.3)


def test_watchdog_freshness_counts_from_capture_not_arrival():
    dog, ctl, clock = _watchdog(deadline=0.3)
    assert dog.feed(0.5, 0.0, 0.0, captured=clock.now - 0.31) is None  # spent its deadline on the link
    dog.check()
    assert dog.stale_replies == 1 and ctl.history[-1][1:] == (0.0, 0.0, 0.0)
    assert dog.stops[-1].reason == "stale reply"


def test_watchdog_stops_at_once_when_the_link_drops_and_on_close():
    dog, ctl, clock = _watchdog(deadline=0.3)
    dog.feed(0.4, 0.0, 0.0, captured=clock.now)
    dog.check()
    clock.now += 0.05  # well inside the deadline
    dog.link_down("connection reset")
    dog.check()
    assert ctl.history[-1][1:] == (0.0, 0.0, 0.0)
    assert dog.stops[-1].reason == "link down: connection reset"
    # a fresh command that arrives before the thread ran does not cancel the stop: stop, then move
    dog.link_down("reset again")
    dog.feed(0.2, 0.0, 0.0, captured=clock.now)
    dog.check()
    assert [c[1:] for c in ctl.history][-2:] == [(0.0, 0.0, 0.0), (0.2, 0.0, 0.0)]
    assert dog.stops[-1].reason == "link down: reset again"
    dog.close()
    assert dog.stops[-1].reason == "close" and ctl.history[-1][1:] == (0.0, 0.0, 0.0)
    dog.close()  # idempotent
    assert dog.stops[-1].reason == "close" and len(dog.stops) == 3


def test_watchdog_thread_stops_a_robot_whose_commands_stop_coming():
    ctl = LogController(echo=False)
    with Watchdog(ctl, CommandLimits(), deadline=0.05) as dog:
        import time

        dog.feed(0.3, 0.0, 0.0, captured=time.monotonic())
        deadline = time.monotonic() + 5
        while not dog.stops and time.monotonic() < deadline:
            time.sleep(0.01)
        assert dog.stops and dog.stops[0].reason == "deadline"
        assert dog.stops[0].at >= dog.stops[0].last_fresh  # never before the command expired
    assert [c[1:] for c in ctl.history][0] == (0.3, 0.0, 0.0)
    assert ctl.history[-1][1:] == (0.0, 0.0, 0.0)


def test_commands_are_clamped_per_axis_and_non_finite_values_become_zero():
    lim = CommandLimits(max_forward=0.8, max_backward=0.2, max_lateral=0.4, max_yaw_rate=1.0)
    assert lim.clamp(2.0, -1.0, 3.0) == (0.8, -0.4, 1.0)
    assert lim.clamp(-1.0, 1.0, -3.0) == (-0.2, 0.4, -1.0)
    assert lim.clamp(float("nan"), float("inf"), 0.5) == (0.0, 0.0, 0.5)
    with pytest.raises(ValueError, match="--max-lateral must be a finite number >= 0, got -1"):
        CommandLimits(max_lateral=-1)
    with pytest.raises(ValueError, match="--deadline must be > 0 seconds"):
        Watchdog(LogController(), lim, deadline=0)


# --- prompts ------------------------------------------------------------------------------------------------


def test_prompts_from_command_line_values(tmp_path):
    assert build_prompt(text="the man in red") == P.text_prompt("the man in red")
    assert build_prompt(point="10,20.5", view=1) == P.point_prompt(10, 20.5, view=1)
    assert build_prompt(box="1,2,30,40") == P.box_prompt(1, 2, 30, 40)
    mask = np.zeros((12, 16), np.uint8)
    mask[2:5, 3:9] = 200
    Image.fromarray(mask).convert("RGB").save(tmp_path / "m.png")  # a colour PNG: luminance decides
    got = build_prompt(mask=tmp_path / "m.png")
    assert got["type"] == "mask" and got["mask"].dtype == np.uint8
    np.testing.assert_array_equal(got["mask"], (mask != 0).astype(np.uint8))


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({}, "give exactly one prompt"),
        ({"text": "a", "box": "1,2,3,4"}, r"give exactly one prompt .*\['text', 'box'\]"),
        ({"point": "1"}, "--point X,Y must be 2 comma-separated finite numbers, got '1'"),
        ({"box": "1,2,x,4"}, "--box X1,Y1,X2,Y2 must be 4 comma-separated numbers"),
        ({"box": "5,2,3,4"}, "x1 < x2 and y1 < y2"),
        ({"point": "1,nan"}, "finite numbers"),
        ({"mask": "/nonexistent/m.png"}, "--mask: no file at"),
    ],
)
def test_bad_prompt_values_are_refused_by_name(kwargs, message):
    with pytest.raises(ValueError, match=message):
        build_prompt(**kwargs)


def test_prompts_are_checked_against_the_first_frames_like_the_server_does():
    sizes = [(120, 160), (120, 160)]
    check_prompt(P.box_prompt(0, 0, 160, 120, view=1), sizes)
    with pytest.raises(ValueError, match=r"--box .* must satisfy 0 <= x1 < x2 <= 160"):
        check_prompt(P.box_prompt(10, 10, 161, 50), sizes)
    with pytest.raises(ValueError, match=r"--point 160,5 must satisfy 0 <= x < 160"):
        check_prompt(P.point_prompt(160, 5), sizes)
    with pytest.raises(ValueError, match="--view 2 is out of range: the source gives 2 view"):
        check_prompt(P.point_prompt(1, 1, view=2), sizes)
    with pytest.raises(ValueError, match="--mask is 10x10 but view 0's frame is 160x120"):
        check_prompt(P.mask_prompt(np.ones((10, 10), np.uint8)), sizes)
    with pytest.raises(ValueError, match="no nonzero"):
        check_prompt(P.mask_prompt(np.zeros((120, 160), np.uint8)), sizes)


def test_undecodable_mask_file_is_refused_by_name(tmp_path):
    path = tmp_path / "bad.png"
    path.write_bytes(b"not a png")
    with pytest.raises(ValueError, match="--mask: cannot read 'bad.png' as an image"):
        read_mask(path)


# --- sources and JPEG ---------------------------------------------------------------------------------------


def _smooth(seed: int, h: int = 48, w: int = 64) -> np.ndarray:
    rng = np.random.default_rng(seed)
    coarse = rng.integers(0, 256, (h // 8 + 1, w // 8 + 1, 3), dtype=np.uint8)
    return np.asarray(Image.fromarray(coarse).resize((w, h), Image.BILINEAR))


def test_video_source_reads_every_frame_in_order_as_rgb_then_ends(tmp_path):
    frames = [_smooth(i) for i in range(4)]
    path = tmp_path / "v.avi"
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    for f in frames:
        out.write(np.ascontiguousarray(f[..., ::-1]))
    out.release()
    with VideoSource([path, path]) as src:
        assert src.views == 2
        got = [src.read() for _ in range(4)]
        with pytest.raises(EndOfStream):
            src.read()
    assert [c.index for c in got] == [0, 1, 2, 3]
    assert all(a.timestamp < b.timestamp for a, b in zip(got, got[1:], strict=False))
    for want, capture in zip(frames, got, strict=True):
        assert capture.frames[0].shape == (48, 64, 3) and capture.frames[0].dtype == np.uint8
        # MJPG is lossy: the decoded frame is close to what was written, and in RGB order (not BGR)
        err_rgb = np.abs(capture.frames[0].astype(int) - want).mean()
        err_bgr = np.abs(capture.frames[0].astype(int) - want[..., ::-1]).mean()
        assert err_rgb < 10 and err_rgb < err_bgr / 3
    with pytest.raises(ValueError, match="--input: no video file at"):
        VideoSource([tmp_path / "missing.mp4"])


def test_image_folder_source_pairs_views_by_file_order(tmp_path):
    for view in ("a", "b"):
        (tmp_path / view).mkdir()
        for i in range(3):
            Image.fromarray(_smooth(10 * (view == "b") + i)).save(tmp_path / view / f"{i:03d}.png")
    with ImageFolderSource([tmp_path / "a", tmp_path / "b"], loop=True) as src:
        shots = [src.read() for _ in range(4)]
    np.testing.assert_array_equal(shots[1].frames[1], _smooth(11))
    np.testing.assert_array_equal(shots[3].frames[0], shots[0].frames[0])  # looped
    (tmp_path / "a" / "003.png").write_bytes((tmp_path / "a" / "000.png").read_bytes())
    with pytest.raises(ValueError, match="must hold as many images each"):
        ImageFolderSource([tmp_path / "a", tmp_path / "b"])


def test_jpeg_encoder_backends_agree_and_raw_frames_pass_as_they_are():
    frame = _smooth(3)
    for backend in ("simplejpeg", "pillow"):
        data = JpegEncoder(90, backend).encode(frame)
        assert data[:2] == b"\xff\xd8"
        decoded = np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
        assert np.abs(decoded.astype(int) - frame).mean() < 4
    raw = FrameEncoder(None).encode([frame[:, ::-1]])  # a strided view goes out C-contiguous
    assert raw[0].flags.c_contiguous
    np.testing.assert_array_equal(raw[0], frame[:, ::-1])
    with pytest.raises(ValueError, match="--jpeg-quality must be an int in 1..100, got 0"):
        JpegEncoder(0)
    with pytest.raises(ValueError, match=r"frames\[0\] must be a uint8 \[H, W, 3\] RGB array, got float32"):
        FrameEncoder(None).encode([frame.astype(np.float32)])


# --- connection helpers and records --------------------------------------------------------------------------


def test_stream_url_and_backoff():
    assert stream_url("ws://h:8000") == "ws://h:8000/v1/stream"
    assert stream_url("http://h:8000/") == "ws://h:8000/v1/stream"
    assert stream_url("wss://h/v1/stream") == "wss://h/v1/stream"
    with pytest.raises(ValueError, match="--server must start with ws://"):
        stream_url("ftp://h")
    delays = Backoff(first=0.1, cap=1.0, jitter=0.0).delays()
    assert [round(next(delays), 3) for _ in range(6)] == [0.1, 0.2, 0.4, 0.8, 1.0, 1.0]


def test_record_round_trip_and_truncated_tail(tmp_path):
    path = tmp_path / "run.ussrec"
    frame = _smooth(1)
    with Recorder(path) as rec:
        rec.header({"type": "metadata", "views": 1}, "raw uint8 RGB")
        rec.write("start", prompt=P.box_prompt(1, 2, 3, 4), frames=[frame], timestamp=1.5, reply=None)
        rec.write("step", frames=[b"\xff\xd8jpeg"], timestamp=1.6, seq=1, reply={"type": "result"})
    records = list(read_records(path))
    assert [r["record"] for r in records] == ["header", "start", "step"]
    assert records[0]["metadata"]["views"] == 1 and records[0]["format"] == 1
    np.testing.assert_array_equal(records[1]["frames"][0], frame)
    assert records[2]["frames"] == [b"\xff\xd8jpeg"] and records[2]["timestamp"] == 1.6

    data = path.read_bytes()
    path.write_bytes(data[:-5])  # a run that crashed mid-write
    assert [r["record"] for r in read_records(path)] == ["header", "start"]
    with pytest.raises(RecordError, match="record 2 is cut short"):
        list(read_records(path, strict=True))
    with pytest.raises(ValueError, match="--record: cannot write"):
        Recorder(tmp_path / "no-such-folder" / "run.ussrec")
    path.write_bytes(b"PK\x03\x04" + data[len(MAGIC) :])
    with pytest.raises(RecordError, match="is not a uss-robot record"):
        list(read_records(path))


@pytest.mark.parametrize("module", ["uss_client.robot", "uss_client.bench"])  # (an id "bench" would be skipped)
def test_help_never_prints_the_token_from_the_environment(module, monkeypatch, capsys):
    import importlib

    monkeypatch.setenv("USS_SERVE_TOKEN", "s3cret-token")
    with pytest.raises(SystemExit):
        importlib.import_module(module).main(["--help"])
    out = capsys.readouterr().out
    assert "$USS_SERVE_TOKEN" in out and "s3cret-token" not in out


# --- package boundaries and plugin sources ----------------------------------------------------------------------


def test_the_client_package_imports_neither_the_server_nor_the_simulator():
    """Dependencies run one way: uss_serve and uss_sim import uss_client, never the reverse (a robot PC has
    only uss_client). Checked on the source, since an import test would pass wherever both are installed."""
    import ast
    from pathlib import Path

    import uss_client

    offenders = []
    for path in Path(uss_client.__file__).parent.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module or ""]
            offenders += [f"{path.name}: {n}" for n in names if n.split(".")[0] in ("uss_serve", "uss_sim")]
    assert offenders == []


def test_a_plugin_source_no_installed_package_registers_says_what_to_install(monkeypatch, capsys):
    monkeypatch.setattr(plugins, "entry_points", lambda group: [])
    with pytest.raises(RuntimeError, match=r"--source sim needs the simulator package uss-sim \(pip install \./sim"):
        plugins.open_rig("sim", seed=0)
    argv = ["--server", "ws://127.0.0.1:9", "--source", "sim", "--controller", "sim", "--sim-prompt", "box"]
    assert robot_cli.main(argv) == robot_cli.EXIT_SETUP
    err = capsys.readouterr().err
    assert "uss-robot: error: --source sim needs the simulator package uss-sim" in err
    assert "entry-point group 'uss_client.sources'" in err


def test_the_simulator_registers_its_rig_as_the_sim_source():
    pytest.importorskip("uss_sim")
    from importlib.metadata import entry_points

    registered = {ep.name: ep.value for ep in entry_points(group=plugins.SOURCE_GROUP)}
    assert registered.get("sim") == "uss_sim.robot_plugin:SimRig", registered
