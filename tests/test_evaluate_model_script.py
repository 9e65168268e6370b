"""scripts/evaluate_model.sh and scripts/evaluation_metadata.py: a held-out episode of the embedded default
through a real uss-serve, pooled, turned into the figures a model file carries, and exported with them."""

import json
import os
import subprocess
import sys
from pathlib import Path

from server_harness import free_port, model_metadata

from uss_serve.settings import DEFAULT_MODEL

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


def test_one_block_is_evaluated_pooled_and_carried_into_a_model(tmp_path):
    out = tmp_path / "eval"
    env = {**os.environ, "EPISODES": "1", "PORT": str(free_port())}
    command = ["bash", str(SCRIPTS / "evaluate_model.sh"), str(DEFAULT_MODEL), str(out), "stt:box:1000007"]
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    (cell,) = json.loads((out / "summary.json").read_text())
    assert (cell["split"], cell["prompt"], cell["episodes"], cell["seeds"]) == ("stt", "box", 1, [1000007, 1000007])
    # A rerun finds the block's report and does not run the episode again.
    again = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0 and "from 1000007" not in again.stdout, again.stdout + again.stderr

    figures = tmp_path / "evaluation.json"
    subprocess.run(
        [
            sys.executable,
            str(SCRIPTS / "evaluation_metadata.py"),
            "--model",
            str(out / "summary.json"),
            "--ablation",
            f"memory 0={out / 'summary.json'}",
            "--baselines-from",
            str(DEFAULT_MODEL),
            "--lineage",
            "a test",
            "--out",
            str(figures),
        ],
        check=True,
        timeout=120,
    )
    evaluation = json.loads(figures.read_text())
    assert evaluation["model"]["stt_box"]["SR"] == cell["SR"] and evaluation["lineage"] == ["a test"]
    assert evaluation["ablations"]["memory 0"]["stt_box"]["episodes"] == 1
    assert set(evaluation["teacher"]) >= {"stt_text", "dt_text", "at_text"}  # carried from the default's metadata

    from uss_export.exporter import main as export

    model = tmp_path / "uss.onnx"
    assert export(["--config", "tiny", "--no-verify", "--evaluation", str(figures), "--out", str(model)]) == 0
    assert model_metadata(model)["provenance"]["evaluation"] == evaluation


def test_a_summary_of_two_models_is_refused(tmp_path):
    rows = [
        {
            "label": label,
            "split": "dt",
            "prompt": "box",
            "episodes": 1,
            "seeds": [1, 1],
            "SR": 0.0,
            "SR_ci95": [0.0, 0.8],
            "TR": 0.5,
            "CR": 0.0,
            "outcomes": {"lost": 1},
        }
        for label in ("a", "b")
    ]
    summary = tmp_path / "summary.json"
    summary.write_text(json.dumps(rows))
    command = [
        sys.executable,
        str(SCRIPTS / "evaluation_metadata.py"),
        "--model",
        str(summary),
        "--out",
        str(tmp_path / "ev.json"),
    ]
    done = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "expected the cells of one model" in done.stderr
    assert not (tmp_path / "ev.json").exists()


def test_serve_args_reach_uss_serve(tmp_path):
    """SERVE_ARGS are uss-serve's own arguments: a wrong one stops the script before any episode runs."""
    env = {**os.environ, "PORT": str(free_port()), "SERVE_ARGS": "--device tpu"}
    command = ["bash", str(SCRIPTS / "evaluate_model.sh"), str(DEFAULT_MODEL), str(tmp_path / "e"), "stt:box:1000007"]
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode != 0 and "uss-serve exited before it was ready" in done.stderr
    assert "invalid choice: 'tpu'" in (tmp_path / "e" / "serve.log").read_text()
    assert not list((tmp_path / "e").glob("*.json"))
    # the folder now belongs to those arguments: a rerun with others would pool unlike reports, so it is refused
    other = subprocess.run(command, env={**env, "SERVE_ARGS": ""}, capture_output=True, text=True, timeout=300)
    assert other.returncode == 2 and "was evaluated with SERVE_ARGS='--device tpu'" in other.stderr
