"""Training data: simulator episodes into windows (frame choice, normalisation, labels, prompts), the server's
mask rule, the DAgger writer, and every bad input. The episodes are written by the simulator itself into the
test's tmp folder (2 short episodes), so the reader is tested against the real format."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import uss_sim  # noqa: F401  (before anything imports mujoco: it selects the offscreen backend)
from uss_export import data as D
from uss_export.dagger import collect
from uss_export.torch_memory_bank import TorchMemoryBank
from uss_sim.dataset_cli import main as sim_data_main

from uss_serve import model_config as mc
from uss_serve.prompt_encoding import PromptSpec, model_mask

CFG = mc.get_config("tiny").replace(memory_length=3)
STEPS = 14  # frames per test episode (the episode cap)


@pytest.fixture(scope="module")
def sim_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim")
    assert (
        sim_data_main(
            ["--out", str(root), "--split", "dt", "--episodes", "2", "--seed", "3", "--max-steps", str(STEPS)]
        )
        == 0
    )
    return root


@pytest.fixture(scope="module")
def store(sim_data, tmp_path_factory):
    return D.EpisodeStore([sim_data], tmp_path_factory.mktemp("cache"))


def test_window_frames_prompt_frame_first_then_memory_then_loss_steps():
    assert D.window_frames(0, 2, 3) == ([0, 1], 0)
    assert D.window_frames(2, 2, 3) == ([0, 1, 2, 3], 2)
    assert D.window_frames(4, 2, 3) == ([0, 1, 2, 3, 4, 5], 4)
    # j - L > 1: frame 0 (the prompt frame) and then exactly the L frames before j
    assert D.window_frames(10, 2, 3) == ([0, 7, 8, 9, 10, 11], 4)
    assert D.window_frames(10, 1, 0) == ([0, 10], 1)
    with pytest.raises(ValueError, match="loss_steps >= 1"):
        D.window_frames(3, 0, 3)


def test_bank_after_context_holds_the_servers_memory():
    """Pushing the window's context frames leaves the L frames before j with ages L .. 1 (frame 0 evicted)."""
    frames, context = D.window_frames(10, 2, CFG.memory_length)
    bank = TorchMemoryBank(CFG, 1, like=torch.zeros(1))
    stamps = torch.tensor(frames, dtype=torch.float32)
    for t in range(context):
        bank.push(torch.full((1, CFG.views, CFG.num_tokens, CFG.dim), float(stamps[t])))
    memory, age, valid = bank.read()
    ring = memory[0, 0, : CFG.memory_length, 0, 0]  # which frame each ring slot holds
    held = {int(f): int(a) for f, a in zip(ring, age[0, : CFG.memory_length], strict=True)}
    assert held == {7: 3, 8: 2, 9: 1}
    assert valid[0, : CFG.memory_length].all() and not valid[0, -1]


def test_index_and_summary(store, sim_data):
    assert len(store) == 2
    index = json.loads((sim_data / "index_dt.json").read_text())
    assert [r.steps for r in store.records] == [e["steps"] for e in index["episodes"]]
    summary = store.summary()
    assert summary["episodes"] == 2 and summary["splits"]["dt"]["seeds"] == [3, 4]
    assert summary["frames"] == sum(e["steps"] for e in index["episodes"])


@pytest.mark.parametrize("prompt", mc.PROMPT_TYPES)
def test_window_matches_the_episode(store, prompt):
    sampler = D.WindowSampler(store, CFG, loss_steps=2)
    ep = store.episode(0)
    t = ep["frames"].shape[0]
    j = t - 2
    item = sampler.window(0, j, prompt)
    frames, context = D.window_frames(j, 2, CFG.memory_length)
    assert item["context_frames"] == context
    mean, std = (torch.tensor(x).view(1, 1, 3, 1, 1) for x in (CFG.image_mean, CFG.image_std))
    want = (torch.from_numpy(np.asarray(ep["frames"][frames])).permute(0, 1, 4, 2, 3).float() / 255 - mean) / std
    torch.testing.assert_close(item["images"], want, rtol=0, atol=0)
    np.testing.assert_array_equal(item["waypoints"].numpy(), ep["waypoints"][frames])
    np.testing.assert_array_equal(item["visibility"].numpy(), ep["visibility"][frames])
    batch = D.collate([item], prompt)
    batch.validate(CFG)
    if prompt == "box":
        np.testing.assert_array_equal(batch.box[0].numpy(), ep["prompt_box"])
    if prompt == "point":
        np.testing.assert_array_equal(batch.point[0].numpy(), ep["prompt_point"])
    if prompt == "text":
        assert int(batch.token_ids[0, 0]) == 49406 and bool(batch.noun_mask[0].any())


def test_mask_follows_the_servers_rule(store):
    mask = store.episode(0)["prompt_mask"]
    spec = PromptSpec("mask", 0, mask=mask.astype(np.uint8))
    server = model_mask(spec, mask.shape, (64, 64))[0]  # [1, h, w]
    np.testing.assert_array_equal(D.model_mask(mask, 64), server)


def test_sampling_is_a_function_of_seed_and_step(store):
    sampler = D.WindowSampler(store, CFG, loss_steps=2, batch_size=2)
    a, b = sampler.sample(0, 5, "box"), sampler.sample(0, 5, "box")
    torch.testing.assert_close(a.images, b.images, rtol=0, atol=0)
    draws = {tuple(sampler.sample(0, s, "box").waypoints[:, -1].flatten().tolist()) for s in range(6)}
    assert len(draws) > 1
    assert a.images.shape[0] == 2
    a.validate(CFG)


def test_batch_of_unequal_windows_keeps_the_prompt_frame():
    short = {
        "images": torch.zeros(3, 1),
        "waypoints": torch.zeros(3, 1),
        "visibility": torch.zeros(3, 1),
        "box": torch.zeros(4),
        "intrinsics": torch.zeros(3, 4),
        "poses": torch.zeros(3, 7),
        "context_frames": 1,
    }
    long = {
        "images": torch.arange(5.0)[:, None],
        "waypoints": torch.zeros(5, 1),
        "visibility": torch.zeros(5, 1),
        "box": torch.zeros(4),
        "intrinsics": torch.zeros(3, 4),
        "poses": torch.zeros(3, 7),
        "context_frames": 3,
    }
    batch = D.collate([short, long], "box")
    assert batch.images[1, :, 0].tolist() == [0.0, 3.0, 4.0] and batch.context_frames == 1
    no_context = {
        **short,
        "images": torch.zeros(2, 1),
        "waypoints": torch.zeros(2, 1),
        "visibility": torch.zeros(2, 1),
        "context_frames": 0,
    }
    with pytest.raises(ValueError, match="collate: a window without context"):
        D.collate([no_context, long], "box")


def test_batches_draw_no_context_free_window(store):
    """memory 0 and 2 loss steps: windows are [0, j, j+1]; j = 0 would be [0, 1] and is moved to j = 1."""
    sampler = D.WindowSampler(store, CFG.replace(memory_length=0), loss_steps=2, batch_size=3)
    for step in range(8):
        batch = sampler.sample(1, step, "point")
        assert batch.images.shape[1] == 3 and batch.context_frames == 1


def test_bad_inputs_name_the_argument(store, sim_data, tmp_path):
    with pytest.raises(FileNotFoundError, match="not a folder"):
        D.read_index(tmp_path / "nope")
    with pytest.raises(FileNotFoundError, match="no index_"):
        D.read_index(tmp_path)
    with pytest.raises(ValueError, match=r"splits: \['at'\] not found"):
        D.read_index(sim_data, ("at",))
    with pytest.raises(ValueError, match="roots"):
        D.EpisodeStore([], tmp_path)
    small = CFG.replace(vision=mc.VisionConfig(image_size=64, patch_size=16, width=64, layers=2, heads=2))
    with pytest.raises(ValueError, match="frames are 128x128, the model input is 64x64"):
        D.WindowSampler(store, small, loss_steps=2).window(0, 0, "box")
    with pytest.raises(ValueError, match="prompt_type"):
        D.WindowSampler(store, CFG).sample(0, 0, "scribble")
    with pytest.raises(ValueError, match="loss_steps"):
        D.WindowSampler(store, CFG, loss_steps=0)
    with pytest.raises(ValueError, match="no episode has 100 frames"):
        D.WindowSampler(store, CFG, loss_steps=100)


def test_dagger_episodes_are_relabelled_by_the_teacher(tmp_path):
    """The still policy drives (the robot never moves) but every label is the teacher's plan for that state."""
    from uss_sim.policies import StillPolicy
    from uss_sim.sim_robot import SimRobot

    robot = SimRobot(views=3, image_size=128, max_steps=8, segment_views=True)
    try:
        index = collect(robot, StillPolicy(), tmp_path, "dt", [11], ("box",), progress=False)
    finally:
        robot.close()
    ep = D.EpisodeStore([tmp_path], tmp_path / "cache").episode(0)
    assert json.loads(index.read_text())["episodes"][0]["prompt"] == "box"
    assert ep["meta"]["dagger"] == {"policy": "still", "prompt": "box", "beta": 0.0, "teacher_steps": 0}
    np.testing.assert_allclose(np.load(tmp_path / "dt_000011.npz")["commands"], 0.0)
    poses = np.load(tmp_path / "dt_000011.npz")["robot_pose"]
    np.testing.assert_allclose(poses, poses[:1].repeat(len(poses), 0), atol=1e-6)  # it stood still
    assert np.abs(ep["waypoints"]).max() > 0.1  # while the teacher's plan moves


def test_folder_weights_share_the_draws_between_folders(sim_data, tmp_path):
    """With weights [0, 1] every window comes from the second folder (e.g. only DAgger rollouts)."""
    from uss_sim.policies import StillPolicy
    from uss_sim.sim_robot import SimRobot

    robot = SimRobot(views=3, image_size=128, max_steps=8, segment_views=True)
    try:
        collect(robot, StillPolicy(), tmp_path / "dagger", "dt", [21], ("text",), progress=False)
    finally:
        robot.close()
    store = D.EpisodeStore([sim_data, tmp_path / "dagger"], tmp_path / "cache")
    dagger_frames = torch.from_numpy(np.array(store.episode(2)["frames"][0])).permute(0, 3, 1, 2).float()
    sampler = D.WindowSampler(store, CFG, loss_steps=2, folder_weights=[0.0, 1.0])
    for step in range(4):
        first = sampler.sample(0, step, "box").images[0, 0]  # [v, 3, h, w] of the window's prompt frame
        mean, std = (torch.tensor(x).view(3, 1, 1) for x in (CFG.image_mean, CFG.image_std))
        torch.testing.assert_close(first, (dagger_frames / 255 - mean) / std)
    with pytest.raises(ValueError, match="folder_weights: expected 2 weights"):
        D.WindowSampler(store, CFG, loss_steps=2, folder_weights=[1.0])
    with pytest.raises(ValueError, match="folder_weights"):
        D.WindowSampler(store, CFG, loss_steps=2, folder_weights=[0.0, 0.0])


def test_target_token_labels_cover_the_target_where_it_is_visible(store):
    ep = store.episode(0)
    t = ep["frames"].shape[0]
    labels = D.target_token_labels(ep, list(range(t)), CFG)  # [t, v, p]
    assert labels.shape == (t, CFG.views, CFG.num_tokens) and labels.min() >= 0 and labels.max() <= 1
    assert np.all(labels.sum(-1)[~ep["visibility"]] == 0)  # not visible -> nothing to find
    # Frame 0: the labelled tokens hold the target's rendered mask (the box prompt's cuboid, projected).
    mask = D.model_mask(ep["prompt_mask"], CFG.image_size)[0]  # [h, w]
    g = CFG.grid
    mask_cover = mask.reshape(g, CFG.image_size // g, g, CFG.image_size // g).mean(axis=(1, 3)).reshape(-1)
    assert mask_cover.sum() > 0
    inside = mask_cover[labels[0, 0] > 0].sum() / mask_cover.sum()
    assert inside > 0.95, inside
    sampler = D.WindowSampler(store, CFG, loss_steps=2)
    item = sampler.window(0, t - 2, "box")
    frames, _ = D.window_frames(t - 2, 2, CFG.memory_length)
    np.testing.assert_array_equal(item["target_tokens"].numpy(), labels[frames])


def test_target_positions_are_robot_frame_metres_that_project_into_the_prompt_box(store):
    from uss_export.petr import quaternion_to_rotation

    ep = store.episode(0)
    t = ep["frames"].shape[0]
    where = D.target_positions(ep, list(range(t)))  # [t, 2]
    assert where.shape == (t, 2) and where.dtype == np.float32
    world = np.linalg.norm(ep["target_pose"][:, :2] - ep["robot_pose"][:, :2], axis=-1)
    np.testing.assert_allclose(np.linalg.norm(where, axis=-1), world, rtol=1e-5)  # a rotation keeps distances
    # Frame 0: the target's floor point, lifted to 1 m, lands between the box prompt's left and right edges.
    pose = ep["poses"][ep["prompt_view"]].astype(np.float64)
    rotation = quaternion_to_rotation(torch.from_numpy(pose[3:])).numpy()  # camera -> robot
    p_cam = rotation.T @ (np.array([where[0, 0], where[0, 1], 1.0]) - pose[:3])
    fx, _, cx, _ = ep["intrinsics"][ep["prompt_view"]]
    u = fx * p_cam[0] / p_cam[2] + cx
    x1, _, x2, _ = ep["prompt_box"]
    assert p_cam[2] > 0 and x1 <= u <= x2, (u, ep["prompt_box"])
    item = D.WindowSampler(store, CFG, loss_steps=2).window(0, t - 2, "box")
    frames, _ = D.window_frames(t - 2, 2, CFG.memory_length)
    np.testing.assert_array_equal(item["target_position"].numpy(), where[frames])


def test_context_frames_caps_the_memory_filling_frames(store):
    t = store.episode(0)["frames"].shape[0]
    sampler = D.WindowSampler(store, CFG, loss_steps=2, context_frames=1)
    item = sampler.window(0, t - 2, "box")
    assert item["context_frames"] == 2 and item["images"].shape[0] == 4  # frame 0, frame t-3, 2 loss steps
    with pytest.raises(ValueError, match="context_frames"):
        D.WindowSampler(store, CFG, context_frames=-1)
