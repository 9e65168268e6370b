"""scripts/train_default.sh end to end at the smallest sizes: every stage runs the real tools (simulator data,
encoder pretraining, uss-train, uss-export, a real uss-serve process rolled out by uss-dagger, fine-tuning,
export), the model to ship comes out, stage times are recorded, a rerun skips what is done, and a training
stage cut short resumes from its checkpoint."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import onnx
import uss_sim  # noqa: F401  (before anything imports mujoco: it selects the offscreen backend)
from server_harness import free_port
from uss_export.checkpoints import load_training_checkpoint

SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "train_default.sh"
SMALL = {
    "STT_EPISODES": "1",
    "DT_EPISODES": "2",
    "AT_EPISODES": "0",
    "MAX_STEPS": "12",
    "VISION_STEPS": "1",
    "BASE_STEPS": "2",
    "BASE_WARMUP": "1",
    "DAGGER_DT": "1",
    "DAGGER_STT": "0",
    "DAGGER_AT": "0",
    "FINAL_STEPS": "2",
    "FINAL_WARMUP": "1",
    "THREADS": "1",
    "PROGRESS": "--no-progress",
}
STAGES = ["data_stt", "data_dt", "vision", "base", "base_export", "dagger", "final", "export"]


def run(out: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, **SMALL, "PORT": str(free_port()), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    return subprocess.run(["bash", str(SCRIPT), str(out)], env=env, capture_output=True, text=True, timeout=900)


def test_the_recipe_runs_every_stage_and_resumes(tmp_path):
    out = tmp_path / "recipe"
    first = run(out)
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    timings = [line.split("\t") for line in (out / "timings.tsv").read_text().splitlines()]
    assert [name for name, _ in timings] == STAGES and all(int(s) >= 0 for _, s in timings)
    assert "train_default: done in" in first.stdout
    for name in ("uss-tiny.onnx", "uss-tiny.text.onnx", "uss-tiny.prompt.onnx"):
        assert (out / "export" / name).is_file(), name
    final = load_training_checkpoint(out / "final" / "uss.pt")
    assert final.meta["init"] == "uss.pt" and final.meta["trained_on"]["folders"] == ["data", "dagger"]
    assert final.meta["vision_checkpoint"] is None and final.config.vision.trainable_blocks == 0
    assert (out / "dagger" / "index_dt.json").is_file()
    metadata = {
        p.key: p.value for p in onnx.load(out / "export" / "uss-tiny.onnx", load_external_data=False).metadata_props
    }
    assert metadata, "the exported model carries its metadata"
    assert list((out / "cache").glob("*.features-*.npy")), "the frozen encoder's features were cached"

    again = run(out)  # everything done: every stage skipped, nothing recorded twice
    assert again.returncode == 0, again.stderr[-3000:]
    assert again.stdout.count("done before, skipped") == len(STAGES)
    assert len((out / "timings.tsv").read_text().splitlines()) == len(STAGES)

    (out / ".done_final").unlink()  # as if killed during fine-tuning: that stage resumes from its checkpoint
    (out / ".done_export").unlink()
    resumed = run(out)
    assert resumed.returncode == 0, resumed.stdout[-3000:] + resumed.stderr[-3000:]
    assert "train_default: final: uss-train --resume" in resumed.stdout
    assert load_training_checkpoint(out / "final" / "uss.pt").step == int(SMALL["FINAL_STEPS"])


def test_turn_away_data_and_presence_weights_enter_both_training_stages(tmp_path):
    """TURN_AWAY=P records a second, perturbed data set before the encoder and both training stages draw it;
    LAMBDA_PRES and PRESENCE_POS_WEIGHT reach both stages' objective."""
    out = tmp_path / "recipe"
    env = {
        **os.environ,
        **SMALL,
        "PORT": str(free_port()),
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
        "TURN_AWAY": "0.2",
        "TURN_AWAY_STT": "0",
        "TURN_AWAY_DT": "1",
        "TURN_AWAY_AT": "0",
        "UNTIL": "final",
        "LAMBDA_PRES": "1.5",
        "PRESENCE_POS_WEIGHT": "4",
    }
    done = subprocess.run(["bash", str(SCRIPT), str(out)], env=env, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    names = [line.split("\t")[0] for line in (out / "timings.tsv").read_text().splitlines()]
    assert names == ["data_stt", "data_dt", "turnaway_dt", "vision", "base", "base_export", "dagger", "final"]
    index = json.loads((out / "turnaway" / "index_dt.json").read_text())
    assert index["turn_away"] == 0.2 and [e["seed"] for e in index["episodes"]] == [800000]
    base = load_training_checkpoint(out / "base" / "uss.pt")
    assert base.meta["trained_on"]["folders"] == ["data", "turnaway"]
    final = load_training_checkpoint(out / "final" / "uss.pt")
    assert final.meta["trained_on"]["folders"] == ["data", "dagger", "turnaway"]
    for stage in (base, final):
        assert (stage.config.lambda_pres, stage.config.presence_pos_weight) == (1.5, 4.0)
    assert not (out / "export").exists(), "UNTIL=final stops before the export"
