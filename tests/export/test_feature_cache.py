"""The frozen encoder's feature cache: a step on cached features computes what a step on the images computes
(losses and gradients), the cache is written once and read back, another encoder never reads it, and a
training encoder is refused. Episodes written by the simulator into the test's tmp folder."""

from __future__ import annotations

import pytest
import torch
import uss_sim  # noqa: F401  (before anything imports mujoco: it selects the offscreen backend)
from small_model import SMALL_CONFIG
from uss_export import data as D
from uss_export.feature_cache import EncoderFeatureCache, encoder_fingerprint
from uss_export.model import USS
from uss_export.optimisation import apply_freezing
from uss_export.recipe import Objective
from uss_export.window_objective import window_loss
from uss_sim.dataset_cli import main as sim_data_main

from uss_serve import model_config as mc

CFG = SMALL_CONFIG.replace(petr_on_tokens=True)
OBJECTIVE = Objective(lambda_token=1.0, lambda_attn=0.5, lambda_pos=1.0)  # every term the default trains with


@pytest.fixture(scope="module")
def sim_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim")
    assert (
        sim_data_main(
            [
                "--out",
                str(root),
                "--split",
                "dt",
                "--episodes",
                "2",
                "--seed",
                "5",
                "--max-steps",
                "12",
                "--image-size",
                "64",
            ]
        )
        == 0
    )
    return root


@pytest.fixture(scope="module")
def store(sim_data, tmp_path_factory):
    return D.EpisodeStore([sim_data], tmp_path_factory.mktemp("cache"))


def build(cfg: mc.USSConfig = CFG, trainable_blocks: int = 0) -> USS:
    torch.manual_seed(0)
    model = USS(cfg, OBJECTIVE)
    apply_freezing(model, trainable_blocks)
    return model


def loss_and_grads(model: USS, batch: D.WindowBatch) -> tuple[dict, dict]:
    model.zero_grad(set_to_none=True)
    terms = window_loss(model, batch)
    terms.total.backward()
    grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    return terms.as_floats(), grads


@pytest.mark.parametrize("prompt", ["box", "mask", "text"])
def test_cached_features_give_the_images_losses_and_gradients(store, prompt):
    model = build()
    sampler = D.WindowSampler(store, CFG, loss_steps=2, batch_size=2, context_frames=2)
    plain = sampler.sample(0, 3, prompt)
    sampler.features = EncoderFeatureCache(model, store)
    cached = sampler.sample(0, 3, prompt)
    assert cached.images is None and plain.features is None
    assert cached.features.shape == (*plain.images.shape[:3], CFG.num_tokens, CFG.vision.width)
    want_terms, want_grads = loss_and_grads(model, plain)
    got_terms, got_grads = loss_and_grads(model, cached)
    assert want_terms["waypoint"] > 0 and want_grads
    for k, v in want_terms.items():
        assert got_terms[k] == pytest.approx(v, rel=1e-5, abs=1e-6), k
    assert got_grads.keys() == want_grads.keys()
    for name, grad in want_grads.items():
        torch.testing.assert_close(got_grads[name], grad, rtol=1e-4, atol=1e-6, msg=name)


def test_an_episode_is_encoded_once_and_read_back(sim_data, tmp_path):
    store = D.EpisodeStore([sim_data], tmp_path)  # an empty cache
    model = build()
    first = EncoderFeatureCache(model, store)
    a = first.frames(1, [0, 3, 4])
    assert first.encoded == 1 and first.path(1).is_file()
    assert first.fingerprint in first.path(1).name
    second = EncoderFeatureCache(model, store)  # a later run: reads the file
    torch.testing.assert_close(second.frames(1, [0, 3, 4]), a, rtol=0, atol=0)
    assert second.encoded == 0
    with torch.no_grad():
        frames = D.normalised_images(store.episode(1)["frames"][[3]], CFG)
        direct = model.image_features(frames).unflatten(0, (1, CFG.views))
    torch.testing.assert_close(a[1:2], direct, rtol=1e-5, atol=1e-5)  # the cache runs the encoder in ORT


def test_another_encoder_never_reads_these_features(store):
    model = build()
    cache = EncoderFeatureCache(model, store)
    with torch.no_grad():
        model.vision.conv1.weight.add_(0.01)
    other = EncoderFeatureCache(model, store)
    assert other.fingerprint != cache.fingerprint and other.path(0) != cache.path(0)
    assert encoder_fingerprint(build()) == cache.fingerprint  # the same weights: the same name


def test_a_training_encoder_is_refused(store):
    model = build(trainable_blocks=1)
    with pytest.raises(ValueError, match="the image encoder trains"):
        EncoderFeatureCache(model, store)
    frozen = build()
    sampler = D.WindowSampler(store, CFG, loss_steps=2, batch_size=1)
    sampler.features = EncoderFeatureCache(frozen, store)
    batch = sampler.sample(0, 0, "box")
    with pytest.raises(ValueError, match="features: precomputed encoder output given, but the image encoder trains"):
        window_loss(model, batch)
    with pytest.raises(ValueError, match="expected exactly one of them"):
        window_loss(frozen, D.WindowBatch(**{**batch.__dict__, "features": None}))
