"""One training stage on a tiny simulator dataset: a few real steps, the checkpoint and its meta, history, curves
and probe, determinism for a seed, resuming equal to running straight through, the exporter reading the result,
and errors that name what is wrong."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
import torch._dynamo  # noqa: F401  (AdamW imports it lazily; loading triton after MuJoCo's EGL context segfaults)
import uss_sim  # noqa: F401  (before anything imports mujoco: it selects the offscreen backend)
from uss_export.checkpoints import load_training_checkpoint
from uss_export.curves import moving_average, plot_curves
from uss_export.exporter import build_model
from uss_export.model import USS
from uss_export.recipe import Objective, Optimiser, Stage, get_recipe
from uss_export.trainer import StageRun, train_stage
from uss_sim.dataset_cli import main as sim_data_main

from uss_serve.model_config import get_config

# The debug recipe with an encoder that trains its last block (so the feature cache is off), 4 steps, and the
# paper's world-model loss on (the debug and tiny recipes leave it out), so that its training path, the EMA
# target and a checkpoint holding them stay tested.
RECIPE = dataclasses.replace(
    get_recipe("debug"),
    base=Stage(steps=4, lr=3e-4, warmup=1, seed=0, batch_size=2, loss_steps=2, context_frames=2),
    optimiser=Optimiser(trainable_vision_blocks=1),
    objective=Objective(lambda_wm=0.2, lambda_token=1.0, lambda_attn=0.5, lambda_pos=1.0),
    probe_windows=3,
)


@pytest.fixture(scope="module")
def sim_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim")
    args = ["--out", str(root), "--split", "stt", "--episodes", "2", "--seed", "1", "--max-steps", "10"]
    assert sim_data_main([*args, "--no-progress"]) == 0
    return root


def stage_run(sim_data, out, **changes) -> StageRun:
    return dataclasses.replace(StageRun(out=out, data=(sim_data,), cache=sim_data / "cache", progress=False), **changes)


@pytest.fixture(scope="module")
def straight(sim_data, tmp_path_factory):
    """4 steps in one go (the reference the other runs are compared with), checkpointed after each."""
    out = tmp_path_factory.mktemp("run") / "a.pt"
    return train_stage(RECIPE, "base", stage_run(sim_data, out, save_every=1))


def _state(path):
    return load_training_checkpoint(path).model_state


def test_checkpoint_meta_history_curves_and_probe(straight, sim_data):
    ckpt = load_training_checkpoint(straight)
    assert ckpt.step == 4 and ckpt.config == get_config("tiny") and ckpt.objective == RECIPE.objective
    identity = ckpt.meta["identity"]
    assert identity["recipe"] == "debug" and identity["stage"] == "base" and identity["schedule"]["lr"] == 3e-4
    assert identity["data"] == [str(sim_data.resolve())]  # kept whole to check a resume
    trained_on = ckpt.meta["trained_on"]
    assert trained_on["episodes"] == 2 and trained_on["splits"]["stt"]["seeds"] == [1, 2]
    assert trained_on["simulator"].startswith("uss-sim ") and ckpt.meta["steps"] == 4
    assert set(ckpt.optimizer_state) == {"optimizer", "scheduler"}
    rows = [json.loads(x) for x in straight.with_suffix(".history.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [0, 1, 2, 3]
    assert [r["prompt"] for r in rows] == ["text", "point", "box", "mask"]  # one type per step, cycled
    assert all(r["world_model"] > 0 and r["token"] > 0 and r["attention"] > 0 and r["position"] > 0 for r in rows)
    assert rows[-1]["total"] == pytest.approx(
        sum(rows[-1][k] * w for k, w in (("waypoint", 1.0), ("presence", 0.05), ("world_model", 0.2),
                                         ("token", 1.0), ("attention", 0.5), ("position", 1.0))),
        rel=1e-5,
    )  # fmt: skip
    assert straight.with_suffix(".curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    probes = [json.loads(x) for x in straight.with_suffix(".probe.jsonl").read_text().splitlines()]
    assert [r["step"] for r in probes] == [1, 2, 3, 4]
    assert all(set(r) == {"step", "l1", "l1_median", "pred_std", "label_std"} for r in probes)
    assert len({r["l1_median"] for r in probes}) == 1  # the same fixed windows at every checkpoint


def test_the_exporter_reads_the_checkpoint_and_leaves_the_training_heads_out(straight, sim_data):
    ckpt = load_training_checkpoint(straight)
    model, provenance = build_model("tiny", str(straight))
    assert provenance["trained"] is True and provenance["trained_on"]["episodes"] == 2
    assert provenance["identity"]["data"] == [sim_data.name]  # a model file names the folder only
    for name, value in model.state_dict().items():
        torch.testing.assert_close(value, ckpt.model_state[name], rtol=0, atol=0)
    assert model.target_position_head is None or not any(
        n.startswith("target_position_head") for n, _ in model.inference_named_parameters()
    )  # a training-only head never reaches the export
    # the same weights served without memory (the inference-time ablation): only the bank size changes
    bare, provenance = build_model("tiny", str(straight), memory_length=0)
    assert bare.cfg.memory_length == 0 and provenance["memory_length_override"]["served"] == 0


def test_training_moved_the_trainable_weights_only(straight):
    torch.manual_seed(0)  # the stage's seed: its initial weights
    init = USS(get_config("tiny"), RECIPE.objective, RECIPE.optimiser.planner_init).state_dict()
    trained = _state(straight)
    assert not torch.equal(init["representation.proj.weight"], trained["representation.proj.weight"])
    assert torch.equal(init["text.token_embedding.weight"], trained["text.token_embedding.weight"])  # frozen
    last = f"vision.features.{get_config('tiny').vision.layers - 1}.conv.0.weight"  # the MobileNetV2 trunk's
    stem = "vision.features.0.0.weight"
    assert not torch.equal(init[last], trained[last])  # the one trainable block
    assert torch.equal(init[stem], trained[stem])


def test_resumed_run_equals_the_straight_run(straight, sim_data, tmp_path):
    run = stage_run(sim_data, tmp_path / "b.pt")
    train_stage(RECIPE, "base", dataclasses.replace(run, stop_after=2))
    assert load_training_checkpoint(run.out).step == 2
    train_stage(RECIPE, "base", run)
    a, b = _state(straight), _state(run.out)
    assert a.keys() == b.keys()
    for name in a:
        torch.testing.assert_close(b[name], a[name], rtol=0, atol=0, msg=name)
    rows = [json.loads(x) for x in run.out.with_suffix(".history.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [0, 1, 2, 3]


def test_another_seed_gives_other_weights(straight, sim_data, tmp_path):
    other = dataclasses.replace(RECIPE, base=dataclasses.replace(RECIPE.base, seed=1))
    out = train_stage(other, "base", stage_run(sim_data, tmp_path / "c.pt", stop_after=1))
    assert not torch.equal(_state(out)["representation.proj.weight"], _state(straight)["representation.proj.weight"])


def test_the_final_stage_starts_from_the_base_and_mixes_in_the_rollouts(straight, sim_data, tmp_path):
    rollouts = tmp_path / "rollouts"  # stands in for the DAgger folder: another uss-sim-data folder
    args = ["--out", str(rollouts), "--split", "dt", "--episodes", "1", "--seed", "9", "--max-steps", "6"]
    assert sim_data_main([*args, "--no-progress"]) == 0
    final = dataclasses.replace(RECIPE, final=dataclasses.replace(RECIPE.final, lr=1e-4))
    run = stage_run(sim_data, tmp_path / "f.pt", data=(sim_data, rollouts), init=straight, stop_after=1)
    ckpt = load_training_checkpoint(train_stage(final, "final", run))
    assert ckpt.meta["init"] == "a.pt" and ckpt.meta["init_meta"]["steps"] == 4
    assert ckpt.meta["identity"]["schedule"]["lr"] == 1e-4 and ckpt.meta["identity"]["schedule"]["dagger_weight"]
    with pytest.raises(ValueError, match="reads the teacher's folder and the rollouts"):
        train_stage(final, "final", dataclasses.replace(run, out=tmp_path / "g.pt", data=(sim_data,)))


def test_a_resume_with_another_recipe_is_refused(straight, sim_data):
    longer = dataclasses.replace(RECIPE, base=dataclasses.replace(RECIPE.base, steps=5))
    with pytest.raises(ValueError, match="written by another stage or recipe"):
        train_stage(longer, "base", stage_run(sim_data, straight))
    with pytest.raises(ValueError, match="stage: expected one of base, final, final2"):
        train_stage(RECIPE, "middle", stage_run(sim_data, straight))


def test_errors_name_the_problem(sim_data, tmp_path):
    with pytest.raises(FileNotFoundError, match="no index_"):
        train_stage(RECIPE, "base", stage_run(sim_data, tmp_path / "x.pt", data=(tmp_path,)))
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="device cuda: PyTorch sees no CUDA device here"):
            train_stage(RECIPE, "base", stage_run(sim_data, tmp_path / "x.pt", device="cuda"))
    with pytest.raises(ValueError, match="device: expected cpu, cuda or cuda:N, got 'tpu'"):
        train_stage(RECIPE, "base", stage_run(sim_data, tmp_path / "x.pt", device="tpu"))
    assert not (tmp_path / "x.pt").exists()


def test_the_feature_cache_gives_the_weights_the_encoder_gives(sim_data, tmp_path):
    """With the encoder frozen, each episode is encoded once; training on those features is training on images."""
    frozen = dataclasses.replace(RECIPE, optimiser=Optimiser(trainable_vision_blocks=0, planner_init="xavier"))
    cached = train_stage(frozen, "base", stage_run(sim_data, tmp_path / "cached.pt", stop_after=2))
    assert list((sim_data / "cache").glob("*.features-*.npy"))  # the frozen encoder ran once per episode
    plain = train_stage(frozen, "base", stage_run(sim_data, tmp_path / "plain.pt", stop_after=2, feature_cache=False))
    cached, plain = _state(cached), _state(plain)  # loaded once: each is a few hundred tensors
    for name, value in plain.items():
        if name.endswith("attn.k.bias"):
            # softmax ignores a shift shared by every key, so a key bias's gradient is zero up to rounding;
            # Adam scales that rounding (ORT's features against torch's) up to full steps of either sign.
            continue
        # the cache's features come from ONNX Runtime, the plain run's from torch: Adam turns their ~1e-6
        # difference into weight differences of up to ~3e-5, a thirtieth of one step at lr 1e-3
        torch.testing.assert_close(cached[name], value, rtol=1e-4, atol=1e-4, msg=name)


def test_curves(tmp_path):
    np.testing.assert_allclose(moving_average(np.array([1.0, 3.0, 5.0, 7.0]), 2), [1.0, 2.0, 4.0, 6.0])
    with pytest.raises(ValueError, match="window"):
        moving_average(np.ones(3), 0)
    with pytest.raises(ValueError, match="history"):
        plot_curves([], tmp_path / "x.png")
    with pytest.raises(ValueError, match="lack"):
        plot_curves([{"step": 0, "total": 1.0}], tmp_path / "x.png")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_a_cuda_run_matches_the_cpu_run_and_loads_on_the_cpu(straight, sim_data, tmp_path):
    ckpt = load_training_checkpoint(train_stage(RECIPE, "base", stage_run(sim_data, tmp_path / "g.pt", device="cuda")))
    assert ckpt.meta["device"].startswith("cuda")
    cpu, gpu = _state(straight), ckpt.model_state
    assert all(v.device.type == "cpu" for v in gpu.values())
    for name in cpu:  # same data, seed and steps: the weights agree up to float reordering on the GPU
        torch.testing.assert_close(gpu[name], cpu[name], rtol=1e-3, atol=1e-4, msg=name)
