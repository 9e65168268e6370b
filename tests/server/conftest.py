"""Fixtures of the server tests (the shared `uss-serve` process is in tests/conftest.py)."""

import subprocess

import pytest
from fleet_harness import Balancer
from server_harness import ServerProcess, model_config, model_file

from uss_serve.haproxy_config import Replica


@pytest.fixture(scope="module")
def views():
    """The view count of the model the shared server serves."""
    return model_config(model_file()).views


@pytest.fixture()
def fleet(tmp_path):
    """Two replicas, r1 and r2, behind a real HAProxy: (balancer, {name: server process})."""
    with ServerProcess("--replica", "r1") as r1, ServerProcess("--replica", "r2") as r2:
        replicas = [Replica("r1", "127.0.0.1", r1.port), Replica("r2", "127.0.0.1", r2.port)]
        with Balancer(replicas, tmp_path) as lb:
            yield lb, {"r1": r1, "r2": r2}


@pytest.fixture
def uss_serve_cli(capsys, monkeypatch):
    """`uss-serve ARGS` as `main(ARGS)` in the test process: the same parser and checks, without starting a Python
    process per call. `uss_serve_cli(*args)` returns a CompletedProcess (exit status, stdout, stderr). A run that
    passed every check would go on to serve: binding its port fails the test instead of serving until a timeout."""
    from uss_serve import cli

    def refuse_to_serve(host: str, port: int):
        raise AssertionError(f"uss-serve passed its checks and would serve on {host}:{port}")

    monkeypatch.setattr(cli, "_bind", refuse_to_serve)

    def run(*args: str) -> subprocess.CompletedProcess:
        capsys.readouterr()
        try:
            code = cli.main(list(args))
        except SystemExit as exc:  # argparse: --help (0) and refusals (2)
            code = exc.code
        out = capsys.readouterr()
        return subprocess.CompletedProcess(["uss-serve", *args], code, out.out, out.err)

    return run
