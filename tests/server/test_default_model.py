"""The embedded default follows a person: one held-out STT episode through a real uss-serve serving the model
that ships in the package, against standing still on the same seed.

A closed loop over ~140 steps can drift apart between CPUs (ONNX Runtime's kernels round differently), so
the test asks for a wide margin over the lower bound rather than for an exact outcome. In the README's evaluation
the default followed this episode for 110 of its 141 steps (TR 0.78) and standing still for 20 of 300 (0.07)."""

import json

import pytest
from server_harness import ServerProcess, model_file, model_metadata
from uss_sim.eval_cli import main

from uss_serve.settings import DEFAULT_MODEL

SEED = 1000007  # held out: training and DAgger episodes use seeds below 1000000


def _tracking_rate(tmp_path, name: str, *policy: str) -> float:
    table = tmp_path / name
    rc = main(
        [
            *policy,
            "--split",
            "stt",
            "--prompt",
            "box",
            "--episodes",
            "1",
            "--seed",
            str(SEED),
            "--table",
            str(table),
            "--no-progress",
        ]
    )
    assert rc == 0
    episode = json.loads(table.with_suffix(".json").read_text())["episodes"][0]
    return episode["following_steps"] / episode["steps"]


@pytest.fixture
def default_server(request):
    """The shared server (conftest.py) where the test model is the embedded default, else a server of its own."""
    if model_file().resolve() == DEFAULT_MODEL.resolve():
        yield request.getfixturevalue("server")
    else:
        with ServerProcess(model=DEFAULT_MODEL) as server:
            yield server


def test_the_embedded_default_is_trained_and_follows(tmp_path, default_server):
    assert model_metadata(DEFAULT_MODEL)["provenance"].get("trained") is True, "the embedded default must be trained"
    still = _tracking_rate(tmp_path, "still", "--policy", "still")
    server = default_server
    served = _tracking_rate(tmp_path, "served", "--server", f"ws://{server.host}:{server.port}")
    assert served >= still + 0.3, (served, still)
