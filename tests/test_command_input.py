"""The last-command input (cfg.command_input, not the paper's): the data's label, the model's use of it, the
exported graph, and the server feeding it the command it sent last (a real uss-serve against the reference)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from server_harness import Reference, ServerProcess, WsClient, assert_result_matches, make_frames
from uss_client import protocol as P
from uss_export.data import drop_commands, last_commands
from uss_export.exporter import export_model, read_metadata
from uss_export.model import USS
from uss_export.training import WindowBatch

from uss_serve import model_config as mc
from uss_serve.engine import Engine


def _config() -> mc.USSConfig:
    return mc.get_config("tiny").replace(command_input=True, memory_length=2)


def test_last_commands_are_the_commands_sent_before_each_frame():
    commands = np.arange(15, dtype=np.float32).reshape(5, 3)
    got = last_commands({"commands": commands}, [0, 1, 3, 4])
    np.testing.assert_array_equal(got, [[0, 0, 0], commands[0], commands[2], commands[3]])
    assert got.dtype == np.float32


def _batch_with_commands(b: int = 4, t: int = 6) -> WindowBatch:
    commands = torch.arange(1, b * t * 3 + 1, dtype=torch.float32).reshape(b, t, 3)  # no zero entry
    return WindowBatch(
        images=None,
        waypoints=torch.zeros(b, t, 4, 2),
        visibility=torch.zeros(b, t, 3),
        intrinsics=torch.zeros(b, 3, 4),
        poses=torch.zeros(b, 3, 7),
        geometry_valid=torch.ones(b, dtype=torch.bool),
        prompt_type="box",
        last_command=commands,
    )


def test_command_dropout_zeroes_whole_frames_at_its_rate_and_is_a_function_of_seed_and_step():
    batch = _batch_with_commands()
    assert drop_commands(batch, 0.0, seed=0, step=0) is batch  # off: untouched
    dropped = [drop_commands(batch, 0.3, seed=0, step=step).last_command for step in range(200)]
    for got in dropped[:5]:  # a frame keeps its whole command or none of it
        kept = got.ne(0).all(-1)
        assert torch.equal(got.eq(0).all(-1), ~kept)
        torch.testing.assert_close(got[kept], batch.last_command[kept])
    share = float(torch.stack([got.eq(0).all(-1) for got in dropped]).float().mean())
    assert 0.25 < share < 0.35  # 4,800 frames at p = 0.3
    torch.testing.assert_close(drop_commands(batch, 0.3, seed=0, step=7).last_command, dropped[7])
    assert not torch.equal(drop_commands(batch, 0.3, seed=1, step=7).last_command, dropped[7])
    assert not torch.equal(dropped[7], dropped[8])
    plain = WindowBatch(**{**batch.__dict__, "last_command": None})  # a model without the input
    assert drop_commands(plain, 0.3, seed=0, step=0) is plain
    with pytest.raises(ValueError, match="0 <= p < 1"):
        drop_commands(batch, 1.0, seed=0, step=0)


def test_the_plan_reads_the_last_command():
    torch.manual_seed(0)
    model = USS(_config()).eval()
    inputs = {k: torch.from_numpy(v) for k, v in mc.example_step_inputs(model.cfg).items()}
    with torch.no_grad():
        still = model.step(**{**inputs, "last_command": torch.zeros(1, 3)}).waypoints
        moving = model.step(**{**inputs, "last_command": torch.tensor([[0.8, 0.0, 0.3]])}).waypoints
    assert not torch.allclose(still, moving)
    with torch.no_grad():  # the yaw rate is not read: the turn must come from the images
        turning = model.step(**{**inputs, "last_command": torch.tensor([[0.8, 0.0, -0.9]])}).waypoints
    torch.testing.assert_close(turning, moving)
    with pytest.raises(TypeError, match="last_command"):
        model.step(**{**inputs, "last_command": None})
    plain = USS(mc.get_config("tiny")).eval()  # the paper's contract: no such input
    assert "last_command" not in mc.step_inputs(plain.cfg)


@pytest.fixture(scope="module")
def command_model(tmp_path_factory: pytest.TempPathFactory):
    torch.manual_seed(0)
    model = USS(_config()).eval()
    with torch.no_grad():  # spread the fresh zero biases so the command token moves the plan visibly
        model.waypoint_head.command_embed.weight.mul_(20.0)
    paths = export_model(model, tmp_path_factory.mktemp("cmd") / "uss.onnx", {"weights": "test", "trained": True})
    return paths[""]


def test_the_exported_graph_takes_the_command_and_the_server_loads_it(command_model):
    engine = Engine(command_model)  # the contract check accepts the extra input
    assert engine.config.command_input
    assert [i.name for i in engine._step.get_inputs()][-1] == "last_command"
    assert read_metadata(command_model)["config"]["command_input"] is True


def test_a_served_session_feeds_the_command_it_sent_last(command_model):
    """Over a real socket, every step's reply equals the reference's, which feeds its own previous command
    (zeros before the first and after a reset); a session that fed zeros instead would plan otherwise from the
    second step on, so the input is really used."""
    views = _config().views
    ref, forgetful = Reference(command_model), Reference(command_model)
    prompt = P.point_prompt(80, 60)
    with ServerProcess(model=command_model) as server, WsClient(server) as ws:
        frames = make_frames(views, 0)
        reply = ws.request(P.start_message(prompt, frames, timestamp=10.0))
        assert reply["type"] == P.SESSION, reply
        assert_result_matches(reply["result"], ref.open(prompt, frames, 10.0))
        forgetful.open(prompt, frames, 10.0)
        for i in range(1, 4):
            frames = make_frames(views, i)
            got = ws.request(P.step_message(frames, timestamp=10.0 + 0.1 * i, seq=i, epoch=0))
            want = ref.step(frames, 10.0 + 0.1 * i)
            assert_result_matches(got, want)
            forgetful.command = None  # as if its last command were always zero
            assert not np.allclose(want["waypoints"], forgetful.step(frames, 10.0 + 0.1 * i)["waypoints"], atol=1e-4)
        assert ws.request(P.reset_message())["type"] == P.RESET_DONE  # the command is forgotten with the memory
        ref.reset()
        frames = make_frames(views, 9)
        got = ws.request(P.step_message(frames, timestamp=12.0, seq=1, epoch=1))
        assert_result_matches(got, ref.step(frames, 12.0))


def test_command_feed_zeros_serves_the_image_pathway_alone(command_model):
    """`uss-serve --command-feed zeros`: every step equals the reference fed a zero command, which the default
    feed does not (the test above), so the switch really changes what the model reads."""
    views = _config().views
    forgetful = Reference(command_model)
    prompt = P.point_prompt(80, 60)
    with ServerProcess("--command-feed", "zeros", model=command_model) as server, WsClient(server) as ws:
        frames = make_frames(views, 0)
        reply = ws.request(P.start_message(prompt, frames, timestamp=10.0))
        assert_result_matches(reply["result"], forgetful.open(prompt, frames, 10.0))
        for i in range(1, 4):
            frames = make_frames(views, i)
            got = ws.request(P.step_message(frames, timestamp=10.0 + 0.1 * i, seq=i, epoch=0))
            forgetful.command = None
            assert_result_matches(got, forgetful.step(frames, 10.0 + 0.1 * i))
