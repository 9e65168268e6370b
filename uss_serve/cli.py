"""`uss-serve`: load a USS export, warm it up, and serve it over WebSocket and HTTP."""

from __future__ import annotations

import argparse
import logging
import os
import socket
import sys
from pathlib import Path

import uvicorn
from uss_client import protocol as P

from uss_serve import core
from uss_serve.app import create_app
from uss_serve.console import PREFIX as CONSOLE_PATH
from uss_serve.drain import DrainingServer
from uss_serve.engine import Engine, ModelError
from uss_serve.settings import DEFAULT_MODEL, Settings
from uss_serve.velocity import VelocityLimits


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="uss-serve",
        description="Serve a USS embodied-visual-tracking model: camera frames and a target prompt (text, point, "
        f"box, mask) in, waypoints and a velocity command out. WebSocket {P.WS_PATH} (msgpack) and HTTP "
        f"{P.HTTP_SESSIONS}; health at /v2/health/live and /v2/health/ready, metrics at /metrics, "
        "API docs at /docs. Protocol: docs/PROTOCOL.md.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    _add_server_args(p, Settings())
    _add_velocity_args(p, VelocityLimits())
    p.add_argument(
        "--log-level",
        default="warning",
        choices=("debug", "info", "warning", "error"),
        help="log level of the server and its HTTP layer",
    )
    return p


def _add_server_args(p: argparse.ArgumentParser, d: Settings) -> None:
    """The model, where it is served, who may connect, and how much it takes on."""
    p.add_argument(
        "--model",
        type=Path,
        default=None,
        help=f"main ONNX file of a uss-export (NAME.onnx; NAME.text.onnx and NAME.prompt.onnx beside it); "
        f"default: the embedded {DEFAULT_MODEL.name}",
    )
    p.add_argument("--host", default=d.host, help="address to bind; without --token keep it on loopback")
    p.add_argument("--port", type=int, default=d.port, help="TCP port (0 = any free port, printed at start)")
    p.add_argument(
        "--device",
        choices=("cpu", "cuda"),
        default=d.device,
        help="cpu, or cuda through ONNX Runtime's CUDA provider (needs onnxruntime-gpu)",
    )
    p.add_argument(
        "--threads",
        type=int,
        default=d.threads,
        help="ONNX Runtime intra-op threads (0 = the CPU cores this process may use); the Rust "
        "preprocessing runs on 1 thread beside them",
    )
    p.add_argument("--max-sessions", type=int, default=d.max_sessions, help="sessions held at once")
    p.add_argument(
        "--session-idle-timeout",
        type=float,
        default=d.session_idle_timeout,
        help="seconds without a message before a session ends (a client may reconnect and resume within it)",
    )
    p.add_argument(
        "--token",
        default=argparse.SUPPRESS,  # read from the environment after parsing, so --help never prints it
        help=f"bearer token every HTTP and WebSocket request must carry (default: ${P.TOKEN_ENV}, else none)",
    )
    p.add_argument("--ssl-certfile", type=Path, default=None, help="TLS certificate (PEM); serve https/wss")
    p.add_argument("--ssl-keyfile", type=Path, default=None, help="TLS private key (PEM), with --ssl-certfile")
    p.add_argument(
        "--max-payload-bytes", type=int, default=d.max_payload_bytes, help="largest accepted message or HTTP body"
    )
    p.add_argument(
        "--drain-timeout",
        type=float,
        default=d.drain_timeout,
        help="on SIGTERM: stop taking sessions, tell connected clients to move, and exit once they have gone or "
        "after this many seconds (0 = exit at once)",
    )
    p.add_argument(
        "--replica",
        default=None,
        help="this server's name behind a load balancer (lowercase letters and digits): its session ids start "
        "with NAME-, which the balancer routes on (deploy/haproxy.cfg, docs/FLEET.md)",
    )
    p.add_argument(
        "--batch-max",
        type=int,
        default=d.batch_max,
        help="step up to this many waiting sessions in one batched graph call (useful on a GPU)",
    )


def _add_velocity_args(p: argparse.ArgumentParser, v: VelocityLimits) -> None:
    lim = p.add_argument_group("velocity limits (robot frame: +x forward, +y left, +yaw counter-clockwise)")
    lim.add_argument("--max-forward", type=float, default=v.max_forward, help="m/s")
    lim.add_argument("--max-backward", type=float, default=v.max_backward, help="m/s (0 = never reverse)")
    lim.add_argument("--max-lateral", type=float, default=v.max_lateral, help="m/s")
    lim.add_argument("--max-yaw-rate", type=float, default=v.max_yaw_rate, help="rad/s")
    lim.add_argument("--max-linear-accel", type=float, default=None, help="m/s^2 (default: no limit)")
    lim.add_argument("--max-yaw-accel", type=float, default=None, help="rad/s^2 (default: no limit)")


def _settings(args: argparse.Namespace) -> Settings:
    limits = VelocityLimits(
        args.max_forward,
        args.max_backward,
        args.max_lateral,
        args.max_yaw_rate,
        args.max_linear_accel,
        args.max_yaw_accel,
    )
    return Settings(
        model=args.model or DEFAULT_MODEL,
        host=args.host,
        port=args.port,
        device=args.device,
        threads=args.threads,
        max_sessions=args.max_sessions,
        session_idle_timeout=args.session_idle_timeout,
        token=getattr(args, "token", None) or os.environ.get(P.TOKEN_ENV),
        ssl_certfile=args.ssl_certfile,
        ssl_keyfile=args.ssl_keyfile,
        max_payload_bytes=args.max_payload_bytes,
        batch_max=args.batch_max,
        replica=args.replica,
        drain_timeout=args.drain_timeout,
        velocity=limits,
    )


def _bind(host: str, port: int) -> socket.socket:
    family = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0][0]
    # IPPROTO_TCP explicitly: asyncio sets TCP_NODELAY on accepted connections only for sockets it can see are
    # TCP; without it every kept-alive HTTP reply waited ~40 ms on Nagle plus the client's delayed ACK.
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, port))
    sock.set_inheritable(True)
    return sock


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        settings = _settings(args)
    except ValueError as exc:
        parser.error(str(exc))
    logging.basicConfig(level=args.log_level.upper(), format="uss-serve: %(levelname)s %(message)s")

    core.set_num_threads(1)  # the ORT intra-op threads own the cores; preprocessing stays on the worker thread
    try:
        engine = Engine(settings.model, settings.device, settings.intra_op_threads)
    except (ModelError, ValueError) as exc:
        print(f"uss-serve: error: {exc}", file=sys.stderr)
        return 2
    try:
        sock = _bind(settings.host, settings.port)
    except OSError as exc:
        print(f"uss-serve: error: cannot bind {settings.host}:{settings.port}: {exc.strerror or exc}", file=sys.stderr)
        return 2

    host, port = sock.getsockname()[:2]
    shown = f"[{host}]" if ":" in host else host
    tls = settings.ssl_certfile is not None
    base = f"{'https' if tls else 'http'}://{shown}:{port}"
    ws_url = f"{'wss' if tls else 'ws'}://{shown}:{port}{P.WS_PATH}"
    address = f"{base} (WebSocket {ws_url}; operator console {base}{CONSOLE_PATH} in a browser)"
    if settings.token is not None:
        auth = "bearer token required"
    elif settings.loopback_only:
        auth = "no --token: loopback only, anyone on this machine may connect"
    else:
        auth = f"WARNING no --token on {host}: anyone who can reach this address can drive the robot"

    def on_ready(eng: Engine, seconds: float) -> None:
        print(f"uss-serve ready: {eng.describe()}; warm-up {seconds:.1f} s; listening on {address}; {auth}", flush=True)

    app = create_app(settings, engine, on_ready=on_ready)
    config = uvicorn.Config(
        app,
        log_level=args.log_level,
        lifespan="on",
        access_log=args.log_level in ("debug", "info"),
        # The protocol layer closes a connection (1009) past this size; below it the handler answers
        # `payload_too_large` and the connection stays open.
        ws_max_size=2 * settings.max_payload_bytes,
        h11_max_incomplete_event_size=64 * 1024,
        ssl_certfile=settings.ssl_certfile,
        ssl_keyfile=settings.ssl_keyfile,
        timeout_graceful_shutdown=5,
    )
    DrainingServer(config, app, settings.drain_timeout).run(sockets=[sock])
    return 0


if __name__ == "__main__":
    sys.exit(main())
