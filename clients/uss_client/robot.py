"""`uss-robot`: follow one person. Camera frames go to a uss-serve, velocity commands come back to the robot.

    uss-robot --server ws://HOST:8000 --source realsense --box 210,80,330,400 --controller unitree \\
              --network-interface eth0
    uss-robot --server ws://HOST:8000 --source video --input front.mp4 --text "the man in the red jacket"
    uss-robot --server ws://HOST:8000 --source realsense --prompt-from console   # name the target on the console
    uss-robot --server ws://HOST:8000 --replay run.ussrec

Safety first: every command passes the watchdog (watchdog.py), which clamps it to --max-* and stops the robot
when no fresh command came within --deadline, the link drops, the client exits, Ctrl-C is pressed or anything
raises. Exit status: 0 done, 1 replay differs from its record, 2 bad arguments or setup, 3 the server or the
link failed, 130 interrupted.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import signal
import sys
import threading
from pathlib import Path

import numpy as np
from websockets.exceptions import WebSocketException

from uss_client import protocol as P
from uss_client.cli_format import HelpFormatter
from uss_client.connection import Backoff, OutageTooLong, SessionClient
from uss_client.controllers import CommandLimits, Controller, LogController, UnitreeController
from uss_client.drive import DriveLimits, drive, replay
from uss_client.jpeg import FrameEncoder, JpegEncoder, JpegUnavailable
from uss_client.plugins import Rig, open_rig
from uss_client.prompting import build_prompt, parse_floats
from uss_client.recording import Recorder, RecordError, read_records
from uss_client.runlog import RunLog
from uss_client.sources import FrameSource, ImageFolderSource, RealSenseSource, VideoSource
from uss_client.watchdog import DEFAULT_DEADLINE_S, Watchdog

EXIT_OK, EXIT_MISMATCH, EXIT_SETUP, EXIT_LINK, EXIT_INTERRUPTED = 0, 1, 2, 3, 130


def build_parser() -> argparse.ArgumentParser:
    lim = CommandLimits()
    p = argparse.ArgumentParser(
        prog="uss-robot",
        description="Robot client for uss-serve: streams camera frames, executes the returned velocity "
        "commands behind a watchdog, reconnects and resumes its session. Robot frame: +x forward, +y left, "
        "+yaw counter-clockwise; m/s and rad/s.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("--server", required=True, help="ws://HOST:PORT of the uss-serve (wss:// with TLS)")
    # The environment's token is read after parsing, never as the default: --help would print it.
    p.add_argument("--token", default=None, help=f"bearer token (default: ${P.TOKEN_ENV})")

    src = p.add_argument_group("frames")
    src.add_argument("--source", choices=("realsense", "video", "images", "sim"), help="where frames come from")
    src.add_argument(
        "--input",
        action="append",
        default=[],
        metavar="PATH",
        help="video file (--source video) or image folder (--source images); once per view",
    )
    src.add_argument("--loop", action="store_true", help="start video files / image folders again at their end")
    src.add_argument("--serial", action="append", default=[], help="RealSense serial number; once per view")
    src.add_argument("--width", type=int, default=640, help="RealSense colour stream width, pixels")
    src.add_argument("--height", type=int, default=480, help="RealSense colour stream height, pixels")
    src.add_argument("--fps", type=int, default=30, help="RealSense colour stream frame rate")
    src.add_argument(
        "--intrinsics",
        action="append",
        default=[],
        metavar="FX,FY,CX,CY",
        help="camera intrinsics in frame pixels, once per view (RealSense reports its own)",
    )
    src.add_argument(
        "--camera-pose",
        action="append",
        default=[],
        metavar="X,Y,Z,QW,QX,QY,QZ",
        help="camera-in-robot pose (metres; quaternion of OpenCV camera axes), once per view; "
        "RealSense default: a G1 chest mount",
    )
    src.add_argument("--jpeg-quality", type=int, default=85, help="JPEG quality of the frames sent (1..100)")
    src.add_argument("--raw", action="store_true", help="send raw uint8 RGB frames instead of JPEG")

    sim = p.add_argument_group("simulator (--source sim; needs the uss-sim package installed beside this one)")
    sim.add_argument("--sim-seed", type=int, default=0, help="episode seed")
    sim.add_argument("--sim-split", default="stt", help="EVT-Bench-style split: stt, dt or at")
    sim.add_argument("--sim-size", type=int, default=128, help="rendered view side, pixels")
    sim.add_argument("--sim-views", type=int, default=3, help="simulated cameras (front, left, right)")
    sim.add_argument("--sim-prompt", choices=P.PROMPT_TYPES, help="take the episode's own prompt of this type")

    pr = p.add_argument_group("prompt (exactly one, given on the first frame; or --prompt-from console)")
    pr.add_argument(
        "--prompt-from",
        choices=("command-line", "console"),
        default="command-line",
        help="console: start with no target and hold the robot still until the operator names one on the "
        "server's console (http://SERVER/console: click, box, paint or text on the live view)",
    )
    pr.add_argument("--text", help='language prompt, e.g. "the woman in the blue jacket"')
    pr.add_argument("--point", metavar="X,Y", help="a click on the target, pixels")
    pr.add_argument("--box", metavar="X1,Y1,X2,Y2", help="a box around the target, pixels (top-left, bottom-right)")
    pr.add_argument("--mask", type=Path, metavar="PNG", help="target mask, frame-sized PNG (nonzero = target)")
    pr.add_argument("--view", type=int, default=0, help="view the point/box/mask was drawn on")

    ctl = p.add_argument_group("robot")
    ctl.add_argument(
        "--controller",
        choices=("log", "unitree", "sim"),
        default="log",
        help="log: print and record only; unitree: Unitree G1 over SDK2; sim: the simulator",
    )
    ctl.add_argument("--network-interface", default="eth0", help="NIC wired to the G1 (--controller unitree)")
    ctl.add_argument("--rate", type=float, default=10.0, help="control steps per second")
    ctl.add_argument(
        "--deadline",
        type=float,
        default=DEFAULT_DEADLINE_S,
        help="seconds a command stays valid after its frames were captured; then the robot stops",
    )
    ctl.add_argument("--max-forward", type=float, default=lim.max_forward, help="m/s")
    ctl.add_argument("--max-backward", type=float, default=lim.max_backward, help="m/s (0 = never reverse)")
    ctl.add_argument("--max-lateral", type=float, default=lim.max_lateral, help="m/s")
    ctl.add_argument("--max-yaw-rate", type=float, default=lim.max_yaw_rate, help="rad/s")

    run = p.add_argument_group("run")
    run.add_argument("--steps", type=int, default=None, help="stop after this many steps (default: until the end)")
    run.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    run.add_argument("--reply-timeout", type=float, default=1.0, help="seconds to wait for one step's reply")
    run.add_argument(
        "--max-outage",
        type=float,
        default=None,
        help="give up after reconnecting failed for this many seconds (default: keep trying)",
    )
    run.add_argument("--record", type=Path, help="record frames, prompt and replies to this file")
    run.add_argument("--replay", type=Path, help="send a recorded run through --server and compare the replies")
    run.add_argument(
        "--tolerance",
        type=float,
        default=1e-4,
        help="--replay: largest accepted difference of waypoints (m), presence, velocity",
    )
    run.add_argument("--log-file", type=Path, help="write every step and event as JSON lines")
    run.add_argument("--print-every", type=int, default=1, help="print every Nth step (0 = only events)")
    run.add_argument("--log-level", default="warning", choices=("debug", "info", "warning", "error"))
    return p


# --- building the parts ---------------------------------------------------------------------------------------


def _per_view(values: list[str], count: int, name: str, views: int) -> np.ndarray | None:
    if not values:
        return None
    rows = [parse_floats(v, count, name) for v in values]
    if len(rows) == 1 and views > 1:
        rows = rows * views
    if len(rows) != views:
        raise ValueError(f"{name} must be given once, or once per view ({views}), got {len(rows)}")
    return np.asarray(rows, np.float32)


def open_source(args: argparse.Namespace, rig: Rig | None = None) -> FrameSource:
    if args.source == "sim":
        return rig.source()
    if args.source == "realsense":
        views = max(1, len(args.serial))
        poses = _per_view(args.camera_pose, 7, "--camera-pose", views)
        return RealSenseSource(args.serial, args.width, args.height, args.fps, poses)
    source = (
        VideoSource(args.input, loop=args.loop)
        if args.source == "video"
        else ImageFolderSource(args.input, loop=args.loop)
    )
    intrinsics = _per_view(args.intrinsics, 4, "--intrinsics", source.views)
    poses = _per_view(args.camera_pose, 7, "--camera-pose", source.views)
    if (intrinsics is None) != (poses is None):
        source.close()
        raise ValueError("--intrinsics and --camera-pose go together (the server's 3D code needs both)")
    source.intrinsics, source.poses = intrinsics, poses
    return source


def open_controller(args: argparse.Namespace, rig: Rig | None = None) -> Controller:
    if args.controller == "unitree":
        return UnitreeController(args.network_interface)
    if args.controller == "sim":
        if rig is None:
            raise ValueError("--controller sim drives the simulated robot: use it with --source sim")
        return rig.controller()
    return LogController(echo=args.log_level == "debug")


def check_args(args: argparse.Namespace) -> None:
    if args.replay is not None:
        return
    if args.source is None:
        raise ValueError("--source is required (realsense, video, images or sim), unless --replay")
    if args.source in ("video", "images") and not args.input:
        raise ValueError(f"--source {args.source} needs --input PATH (once per view)")
    for name in ("rate", "deadline", "reply_timeout"):
        value = getattr(args, name)
        if not value > 0:
            raise ValueError(f"--{name.replace('_', '-')} must be > 0, got {value!r}")
    if args.steps is not None and args.steps < 0:
        raise ValueError(f"--steps must be >= 0, got {args.steps}")
    if args.deadline < 1.0 / args.rate:
        logging.getLogger("uss_robot").warning(
            "--deadline %.3f s is shorter than one control period (%.3f s): the robot will stop between steps",
            args.deadline,
            1.0 / args.rate,
        )


def _prompt(args: argparse.Namespace, rig: Rig | None) -> dict | None:
    if args.prompt_from == "console":
        if any((args.text, args.point, args.box, args.mask, args.sim_prompt)):
            raise ValueError("--prompt-from console takes the target from the console: give no other prompt")
        return None
    if args.sim_prompt:
        if rig is None:
            raise ValueError("--sim-prompt takes the prompt from the simulated episode: use it with --source sim")
        if any((args.text, args.point, args.box, args.mask)):
            raise ValueError("give either --sim-prompt or one of --text/--point/--box/--mask, not both")
        return rig.prompt(args.sim_prompt)
    return build_prompt(args.text, args.point, args.box, args.mask, args.view)


# --- running ----------------------------------------------------------------------------------------------------


def _raise_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def run_robot(args: argparse.Namespace) -> int:
    log = logging.getLogger("uss_robot")
    runlog = RunLog(args.log_file, args.print_every)
    rig = source = watchdog = recorder = None
    try:
        try:
            check_args(args)
            if args.source == "sim":  # a plugin source: the simulator registers it (uss_client.plugins)
                rig = open_rig(
                    "sim", seed=args.sim_seed, split=args.sim_split, views=args.sim_views, image_size=args.sim_size
                )
            prompt = _prompt(args, rig)
            encoder = FrameEncoder(None if args.raw else JpegEncoder(args.jpeg_quality))
            limits = CommandLimits(args.max_forward, args.max_backward, args.max_lateral, args.max_yaw_rate)
            source = open_source(args, rig)
            controller = open_controller(args, rig)
            recorder = Recorder(args.record) if args.record is not None else None
        except (ValueError, RuntimeError, JpegUnavailable) as exc:
            print(f"uss-robot: error: {exc}", file=sys.stderr)
            return EXIT_SETUP

        def on_stop(event) -> None:
            runlog.event(
                "watchdog",
                f"stopped the robot ({event.reason})",
                reason=event.reason,
                at=event.at,
                last_fresh=event.last_fresh,
            )

        watchdog = Watchdog(controller, limits, args.deadline, on_stop=on_stop).start()

        def on_event(kind: str, message: str) -> None:
            if kind == "link_down":
                watchdog.link_down(message)
            runlog.event(kind, message)

        client = SessionClient(
            args.server,
            args.token,
            reply_timeout=args.reply_timeout,
            backoff=Backoff(),
            max_outage=args.max_outage,
            on_event=on_event,
        )

        async def go() -> dict:
            await client.connect()
            if recorder is not None:
                recorder.header(client.metadata, encoder.description)
            return await drive(
                client,
                source,
                encoder,
                watchdog,
                prompt,
                runlog,
                DriveLimits(args.rate, args.steps, args.duration),
                recorder,
            )

        try:
            asyncio.run(go())
            return EXIT_OK
        except KeyboardInterrupt:
            runlog.event("interrupted", "interrupted: stopping the robot")
            return EXIT_INTERRUPTED
        except (P.ProtocolError, OutageTooLong) as exc:  # OutageTooLong is an OSError: first
            print(f"uss-robot: error: {exc}", file=sys.stderr)
            return EXIT_LINK
        except (OSError, WebSocketException) as exc:
            log.debug("run failed", exc_info=True)
            print(f"uss-robot: error: cannot reach {args.server}: {exc}", file=sys.stderr)
            return EXIT_LINK
        except ValueError as exc:  # a prompt or view count the server's model cannot take
            print(f"uss-robot: error: {exc}", file=sys.stderr)
            return EXIT_SETUP
    finally:
        # Whatever happened above (Ctrl-C, a bug, the server gone), the robot stops before anything else.
        if watchdog is not None:
            watchdog.close()
        if source is not None:
            source.close()
        elif rig is not None:
            rig.close()
        if recorder is not None:
            recorder.close()
        runlog.close()


def run_replay(args: argparse.Namespace) -> int:
    runlog = RunLog(args.log_file, args.print_every)
    try:
        records = read_records(args.replay)
        header = next(records)

        def factory() -> SessionClient:
            return SessionClient(args.server, args.token, reply_timeout=max(args.reply_timeout, 30.0))

        report = asyncio.run(replay(factory, records, runlog, args.tolerance))
    except (RecordError, StopIteration) as exc:
        print(f"uss-robot: error: {exc or 'the record file is empty'}", file=sys.stderr)
        return EXIT_SETUP
    except (P.ProtocolError, OutageTooLong, OSError, WebSocketException) as exc:
        print(f"uss-robot: error: {exc}", file=sys.stderr)
        return EXIT_LINK
    finally:
        runlog.close()
    recorded_model = header.get("metadata", {}).get("model", {})
    out = {"replay": str(args.replay), "recorded_model": recorded_model.get("file"), **vars(report)}
    print(json.dumps(out))
    if report.mismatched:
        print(
            f"uss-robot: {report.mismatched} of {report.compared} replies differ from the record by more than "
            f"{args.tolerance:g}",
            file=sys.stderr,
        )
        return EXIT_MISMATCH
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.token = args.token or os.environ.get(P.TOKEN_ENV)
    logging.basicConfig(level=args.log_level.upper(), format="uss-robot: %(levelname)s %(message)s")
    if threading.current_thread() is not threading.main_thread():  # embedded (tests): leave signals alone
        return run_replay(args) if args.replay is not None else run_robot(args)
    # Ctrl-C and `kill` both raise KeyboardInterrupt where the loop is. Left at Python's default, SIGINT would go
    # to asyncio.run's own handler instead, which only cancels the main task, and on Python 3.11 asyncio.wait_for
    # can swallow that cancellation when its awaitable finishes at the same moment, leaving the robot driving on
    # (the likely cause of tests/client/test_robot_runs.py::test_ctrl_c_stops_the_robot timing out in full CI runs
    # while it never did alone).
    previous = {sig: signal.signal(sig, _raise_interrupt) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        return run_replay(args) if args.replay is not None else run_robot(args)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


if __name__ == "__main__":
    sys.exit(main())
