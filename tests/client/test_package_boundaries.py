"""The client package's boundaries: it imports neither the server nor the simulator, and plugin sources come from
entry points (the simulator registers its rig as `--source sim`)."""

import pytest
from uss_client import plugins
from uss_client import robot as robot_cli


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
