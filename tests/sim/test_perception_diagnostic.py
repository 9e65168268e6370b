"""`uss-sim-diagnose perception`: AUROC and token ownership worked out by hand, and a replay of a recorded
episode through the server's session state for a model with a target head and for one without."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
import torch
import uss_sim  # noqa: F401  (before anything imports mujoco: it selects the offscreen backend)
from uss_export.exporter import export_model
from uss_export.model import USS
from uss_sim.dataset_cli import main as sim_data_main
from uss_sim.diagnostics.cli import main as diagnose
from uss_sim.diagnostics.perception import agreement, auroc, person_tokens, target_bearing

from uss_serve.model_config import get_config


def test_auroc_counts_pairs_and_ties():
    assert auroc(np.array([0.1, 0.4, 0.35, 0.8]), np.array([0, 0, 1, 1])) == pytest.approx(0.75)
    assert auroc(np.array([0.5, 0.5]), np.array([0, 1])) == pytest.approx(0.5)  # a tie counts half
    assert auroc(np.array([0.2, 0.9]), np.array([1, 1])) is None  # one class only: no AUROC


def test_person_tokens_are_the_patches_a_person_covers():
    people = np.zeros((32, 32), np.uint8)  # a 2 x 2 grid of 16 px tokens
    people[:16, :16] = 1  # the target fills token 0
    people[16:, 16:20] = 3  # person 2 covers a quarter of token 3
    people[0, 31] = 4  # person 3: one pixel, not counted
    tokens = person_tokens(people, grid=2)
    assert set(tokens) == {0, 2}
    assert tokens[0].tolist() == [0] and tokens[2].tolist() == [3]


def test_agreement_is_the_correlation_and_the_slope_of_estimate_on_truth():
    truth = [-0.4, -0.1, 0.2, 0.5]
    correlation, slope = agreement([(0.5 * t, t) for t in truth])  # a plan that turns half as far
    assert correlation == pytest.approx(1.0) and slope == pytest.approx(0.5)
    correlation, slope = agreement([(-t + 0.1, t) for t in truth])
    assert correlation == pytest.approx(-1.0) and slope == pytest.approx(-1.0)
    assert agreement([(0.1, 0.2), (0.3, 0.4)]) == (None, None)  # too few frames
    assert agreement([(0.0, t) for t in truth]) == (None, None)  # a constant estimate has no correlation


def test_target_bearing_is_in_the_robot_frame_and_wrapped():
    facing_north = np.array([1.0, 1.0, np.pi / 2])  # (x, y, yaw): +yaw counter-clockwise from +x
    assert target_bearing(facing_north, np.array([1.0, 3.0, 0.0])) == pytest.approx(0.0)  # straight ahead
    assert target_bearing(facing_north, np.array([0.0, 1.0, 0.0])) == pytest.approx(np.pi / 2)  # on its left
    behind_right = target_bearing(np.array([0.0, 0.0, 3.0]), np.array([-1.0, -1.0, 0.0]))  # -3pi/4 - 3, wrapped
    assert behind_right == pytest.approx(-3 * np.pi / 4 - 3.0 + 2 * np.pi)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("heldout")
    args = ["--out", str(root), "--split", "dt", "--episodes", "1", "--seed", "7", "--max-steps", "8"]
    assert sim_data_main([*args, "--no-progress"]) == 0
    return root


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    torch.manual_seed(0)
    out = tmp_path_factory.mktemp("model") / "m.onnx"
    return export_model(USS(get_config("tiny")).eval(), out, {"weights": "seeded-random"})[""]


def test_a_replay_reports_every_view(recorded, exported, tmp_path, capsys):
    out = tmp_path / "report"
    args = ["perception", "--model", str(exported), "--data", str(recorded), "--every", "1", "--out", str(out)]
    assert diagnose([*args, "--no-progress"]) == 0
    report = json.loads(out.with_suffix(".json").read_text())
    assert report["reid_score"] == "target_logits"  # every export of this code has the target head
    rows = report["rows"]
    assert [(r["split"], r["view"]) for r in rows] == [("dt", "front"), ("dt", "left"), ("dt", "right")]
    assert all(r["frames"] == 7 for r in rows)  # frames 1..7 of the 8 (frame 0 carries the prompt)
    front = rows[0]
    assert front["visible"] > 0 and (front["presence_auroc"] is None or 0 <= front["presence_auroc"] <= 1)
    assert "| dt | front | 7 |" in out.with_suffix(".md").read_text()
    [plan] = report["plan"]  # the plan's readings over the frames the front camera shows the target in
    assert plan["split"] == "dt" and plan["frames"] == front["visible"]
    for key in ("bearing_correlation", "bearing_slope", "forward_correlation", "forward_slope"):
        assert plan[key] is None or np.isfinite(plan[key])
    assert "What the plan reads" in out.with_suffix(".md").read_text()
    assert diagnose(["perception", "--model", str(exported), "--data", str(tmp_path), "--no-progress"]) == 2
    assert "no episodes" in capsys.readouterr().err


def test_a_model_without_a_target_head_is_read_through_its_frame_tokens(recorded, exported, capsys):
    # an export from before the target head: the same step graph without its target_logits output, beside
    # the same text and prompt graphs (the metadata names them)
    graph = onnx.load(str(exported))
    kept = [o for o in graph.graph.output if o.name != "target_logits"]
    del graph.graph.output[:]
    graph.graph.output.extend(kept)
    older = exported.with_name("older.onnx")
    onnx.save(graph, str(older))
    assert diagnose(["perception", "--model", str(older), "--data", str(recorded), "--no-progress"]) == 0
    assert "re-identification by cosine to the prompt template" in capsys.readouterr().out
