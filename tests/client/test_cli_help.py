"""The client CLIs' --help (uss-robot, uss-bench)."""

import pytest


@pytest.mark.parametrize("module", ["uss_client.robot", "uss_client.bench"])  # (an id "bench" would be skipped)
def test_help_never_prints_the_token_from_the_environment(module, monkeypatch, capsys):
    import importlib

    monkeypatch.setenv("USS_SERVE_TOKEN", "s3cret-token")
    with pytest.raises(SystemExit):
        importlib.import_module(module).main(["--help"])
    out = capsys.readouterr().out
    assert "$USS_SERVE_TOKEN" in out and "s3cret-token" not in out
