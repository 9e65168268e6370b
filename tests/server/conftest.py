"""Fixtures of the server tests (the shared `uss-serve` process is in tests/conftest.py)."""

import subprocess

import pytest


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
