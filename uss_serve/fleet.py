"""`uss-fleet`: N `uss-serve` replicas and HAProxy in front of them, on one host, for a try-out.

    uss-fleet --replicas 2 --port 8000 -- --threads 1        # arguments after -- go to every uss-serve

Replica i is `uss-serve --replica ri --port BASE+i-1` on 127.0.0.1; HAProxy (Debian's `haproxy`) listens on
--host:--port with the configuration of `uss_serve.haproxy_config`, written beside the logs. Ctrl-C or
SIGTERM stops the balancer and the replicas. A production fleet runs the replicas on their own GPU hosts and
the same configuration with their addresses (deploy/haproxy.cfg, docs/FLEET.md).
"""

from __future__ import annotations

import argparse
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

from uss_serve.haproxy_config import Replica, local_replicas, render


def replica_command(replica: Replica, serve_args: list[str]) -> list[str]:
    return [
        sys.executable,
        "-P",
        "-m",
        "uss_serve.cli",
        "--host",
        replica.host,
        "--port",
        str(replica.port),
        "--replica",
        replica.name,
        *serve_args,
    ]


def wait_ready(name: str, host: str, port: int, process: subprocess.Popen, timeout: float) -> None:
    """Until http://host:port/v2/health/ready answers 200 (a replica, or the balancer once a replica is up)."""
    url = f"http://{host}:{port}/v2/health/ready"
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"{name} exited ({process.returncode}) before it was ready")
        try:
            with urllib.request.urlopen(url, timeout=2):
                return
        except OSError:
            time.sleep(0.2)
    raise RuntimeError(f"{name} was not ready within {timeout:.0f} s")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    serve_args = argv[argv.index("--") + 1 :] if "--" in argv else []
    own = argv[: argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(prog="uss-fleet", description=__doc__.split("\n")[0])
    p.add_argument("--replicas", type=int, default=2, help="uss-serve processes to start")
    p.add_argument("--host", default="127.0.0.1", help="address the balancer binds")
    p.add_argument("--port", type=int, default=8000, help="port the balancer binds")
    p.add_argument("--base-port", type=int, default=8001, help="port of the first replica (the next ones follow)")
    p.add_argument("--logs", type=Path, default=None, help="folder for the replicas' logs and haproxy.cfg")
    p.add_argument("--ready-timeout", type=float, default=120.0, help="seconds each replica may take to warm up")
    args = p.parse_args(own)
    if args.replicas < 1:
        p.error("--replicas must be >= 1")
    haproxy = shutil.which("haproxy")
    if haproxy is None:
        print("uss-fleet: error: haproxy is not installed (Debian: apt-get install haproxy)", file=sys.stderr)
        return 2
    logs = args.logs or Path(tempfile.mkdtemp(prefix="uss-fleet-"))
    logs.mkdir(parents=True, exist_ok=True)
    replicas = local_replicas(args.replicas, args.base_port)
    config = logs / "haproxy.cfg"
    config.write_text(render(replicas, f"{args.host}:{args.port}"))

    processes: list[subprocess.Popen] = []

    def stop(signum=None, frame=None) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)
    try:
        for r in replicas:
            with (logs / f"{r.name}.log").open("w") as out:
                processes.append(subprocess.Popen(replica_command(r, serve_args), stdout=out, stderr=subprocess.STDOUT))
        for r, proc in zip(replicas, processes, strict=True):
            wait_ready(f"replica {r.name}", r.host, r.port, proc, args.ready_timeout)
        with (logs / "haproxy.log").open("w") as out:
            balancer = subprocess.Popen([haproxy, "-db", "-f", str(config)], stdout=out, stderr=subprocess.STDOUT)
        processes.append(balancer)
        wait_ready("haproxy", args.host, args.port, balancer, timeout=30.0)
        print(
            f"uss-fleet ready: {len(replicas)} replicas behind http://{args.host}:{args.port} "
            f"(ws://{args.host}:{args.port}/v1/stream); logs and haproxy.cfg in {logs}",
            flush=True,
        )
        balancer.wait()
        return 1  # the balancer ended on its own: see its log
    except KeyboardInterrupt:
        return 0
    except RuntimeError as exc:
        print(f"uss-fleet: error: {exc}; see {logs}", file=sys.stderr)
        return 2
    finally:
        for proc in reversed(processes):
            if proc.poll() is None:
                proc.terminate()
        for proc in processes:
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()


if __name__ == "__main__":
    sys.exit(main())
