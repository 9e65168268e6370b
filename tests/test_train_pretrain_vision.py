"""`uss-pretrain-vision`: trains the image encoder on simulator frames and writes a checkpoint that the PE
loader (and so `uss-train --vision-checkpoint`) reads like a released PE-Spatial file."""

from __future__ import annotations

import json

import pytest
import torch
import uss_sim  # noqa: F401  (before anything imports mujoco: it selects the offscreen backend)
from uss_export.model import USS
from uss_export.pretrain_vision import main as pretrain_main
from uss_sim.dataset_cli import main as sim_data_main

from uss_serve import model_config as mc


@pytest.fixture(scope="module")
def stt_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("stt")
    assert (
        sim_data_main(["--out", str(root), "--split", "stt", "--episodes", "1", "--seed", "2", "--max-steps", "6"]) == 0
    )
    return root


def test_checkpoint_loads_through_the_pe_loader_and_moved_the_encoder(stt_data, tmp_path):
    out = tmp_path / "vision.pt"
    assert (
        pretrain_main(["--data", str(stt_data), "--out", str(out), "--steps", "2", "--frames", "2", "--no-progress"])
        == 0
    )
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
    again = tmp_path / "again.pt"
    assert (
        pretrain_main(["--data", str(stt_data), "--out", str(again), "--steps", "2", "--frames", "2", "--no-progress"])
        == 0
    )
    torch.testing.assert_close(torch.load(again, weights_only=True)["state_dict"], saved["state_dict"], rtol=0, atol=0)


def test_errors_name_the_problem(stt_data, tmp_path, capsys):
    existing = tmp_path / "x.pt"
    existing.write_bytes(b"")
    assert pretrain_main(["--data", str(stt_data), "--out", str(existing), "--steps", "1", "--no-progress"]) == 2
    assert "exists" in capsys.readouterr().err
    dt = tmp_path / "dt"
    assert sim_data_main(["--out", str(dt), "--split", "dt", "--episodes", "1", "--seed", "2", "--max-steps", "3"]) == 0
    assert pretrain_main(["--data", str(dt), "--out", str(tmp_path / "y.pt"), "--steps", "1", "--no-progress"]) == 2
    assert "stt" in capsys.readouterr().err
