"""The encoder pretraining stage: trains the image encoder on simulator frames and writes a checkpoint that the
PE loader (and so a recipe's base stage) reads like a released PE-Spatial file."""

from __future__ import annotations

import json

import pytest
import torch
import uss_sim  # noqa: F401  (before anything imports mujoco: it selects the offscreen backend)
from uss_export.model import USS
from uss_export.pretrain_vision import pretrain
from uss_sim.dataset_cli import main as sim_data_main

from uss_serve import model_config as mc


@pytest.fixture(scope="module")
def stt_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("stt")
    args = ["--out", str(root), "--split", "stt", "--episodes", "1", "--seed", "2", "--max-steps", "6"]
    assert sim_data_main([*args, "--no-progress"]) == 0
    return root


def run(data, out, steps: int = 2):
    return pretrain("tiny", [data], out, steps=steps, cache=data / "cache", frames=2, progress=False)


def test_checkpoint_loads_through_the_pe_loader_and_moved_the_encoder(stt_data, tmp_path):
    out = run(stt_data, tmp_path / "vision.pt")
    saved = torch.load(out, weights_only=True)
    assert all(k.startswith("visual.") for k in saved["state_dict"])
    meta = json.loads(saved["uss_meta"])
    assert meta["steps"] == 2 and meta["data"]["splits"]["stt"]["episodes"] == 1
    torch.manual_seed(0)
    model = USS(mc.get_config("tiny"))
    before = model.vision.conv1.weight.clone()
    report = model.load_pretrained_vision(out)
    assert len(report.loaded) == len(list(model.vision.state_dict())) and not report.unexpected
    assert not torch.equal(model.vision.conv1.weight, before)
    assert out.with_suffix(".history.jsonl").is_file() and out.with_suffix(".curves.png").stat().st_size > 0
    # Same seed, same data: the same encoder.
    again = run(stt_data, tmp_path / "again.pt")
    torch.testing.assert_close(torch.load(again, weights_only=True)["state_dict"], saved["state_dict"], rtol=0, atol=0)


def test_errors_name_the_problem(stt_data, tmp_path):
    dt = tmp_path / "dt"
    assert sim_data_main(["--out", str(dt), "--split", "dt", "--episodes", "1", "--seed", "2", "--max-steps", "3"]) == 0
    with pytest.raises(ValueError, match="stt"):
        run(dt, tmp_path / "y.pt")
    with pytest.raises(ValueError, match="steps and frames: expected >= 1"):
        run(stt_data, tmp_path / "z.pt", steps=0)
