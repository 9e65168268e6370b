"""`uss-sim-data` keeps its index current and continues a stopped run instead of redoing it; `uss-sim-relabel`
brings old episodes up to the current teacher's labels."""

import json

import numpy as np
import pytest
from uss_sim.control import waypoints_to_velocity
from uss_sim.dataset import load_episode
from uss_sim.dataset_cli import main as sim_data_main
from uss_sim.geometry import world_to_robot_xy
from uss_sim.relabel import main as relabel_main

ARGS = ["--split", "stt", "--seed", "5", "--max-steps", "6", "--image-size", "32"]


def test_rerun_skips_listed_seeds_and_index_lists_all(tmp_path, capsys):
    assert sim_data_main(["--out", str(tmp_path), "--episodes", "1", *ARGS]) == 0
    first = json.loads((tmp_path / "index_stt.json").read_text())
    assert [e["seed"] for e in first["episodes"]] == [5]
    mtime = (tmp_path / "stt_000005.npz").stat().st_mtime_ns
    capsys.readouterr()
    assert sim_data_main(["--out", str(tmp_path), "--episodes", "2", *ARGS]) == 0
    assert "1 episodes already" in capsys.readouterr().err
    index = json.loads((tmp_path / "index_stt.json").read_text())
    assert [e["seed"] for e in index["episodes"]] == [5, 6]
    assert (tmp_path / "stt_000005.npz").stat().st_mtime_ns == mtime  # not rewritten
    assert not list(tmp_path.glob("*.tmp"))


def test_rerun_with_other_settings_is_refused(tmp_path, capsys):
    assert sim_data_main(["--out", str(tmp_path), "--episodes", "1", *ARGS]) == 0
    with pytest.raises(SystemExit, match="other settings"):
        sim_data_main(["--out", str(tmp_path), "--episodes", "1", *ARGS, "--noise", "0.5"])
    with pytest.raises(SystemExit, match="other settings"):
        sim_data_main(["--out", str(tmp_path), "--episodes", "1", *ARGS, "--turn-away", "0.1"])
    # an index written before --turn-away existed was recorded without turn-aways, and is continued as such
    path = tmp_path / "index_stt.json"
    index = json.loads(path.read_text())
    assert index.pop("turn_away") == 0.0
    path.write_text(json.dumps(index))
    assert sim_data_main(["--out", str(tmp_path), "--episodes", "1", *ARGS]) == 0
    with pytest.raises(SystemExit):
        sim_data_main(["--out", str(tmp_path / "x"), "--episodes", "1", *ARGS, "--turn-away", "2"])
    assert "--turn-away: expected a chance per step in [0, 1], got 2.0" in capsys.readouterr().err


def test_relabel_turns_only_the_last_waypoint_to_the_target(tmp_path, capsys):
    src, dst = tmp_path / "old", tmp_path / "new"
    assert sim_data_main(["--out", str(src), "--episodes", "1", *ARGS]) == 0
    path = src / "stt_000005.npz"
    with np.load(path, allow_pickle=False) as data:
        old = {k: data[k] for k in data.files}
    old["waypoints"][:, -1] = old["waypoints"][:, -2] * 2.0  # an older teacher's last waypoint: not at the target
    np.savez_compressed(path, **old)
    assert relabel_main([str(src), "--out", str(dst), "--no-progress"]) == 0
    assert "wrote 1 episodes" in capsys.readouterr().out
    new = load_episode(dst / "stt_000005.npz")
    np.testing.assert_array_equal(new["frames"], old["frames"])
    np.testing.assert_array_equal(new["waypoints"][:, :-1], old["waypoints"][:, :-1])
    for t in range(len(new["waypoints"])):
        target = world_to_robot_xy(new["robot_pose"][t].astype(float), new["target_pose"][t, :2][None].astype(float))[0]
        last = new["waypoints"][t, -1]
        turn = np.arctan2(last[1], last[0]) - np.arctan2(target[1], target[0])
        assert abs(np.arctan2(np.sin(turn), np.cos(turn))) < 1e-5
        np.testing.assert_allclose(new["teacher_commands"][t], waypoints_to_velocity(new["waypoints"][t]), atol=1e-5)
    assert "relabelled" in new["meta"] and (dst / "index_stt.json").is_file()
    with pytest.raises(SystemExit):  # no index: not a dataset folder
        relabel_main([str(tmp_path / "nothing"), "--out", str(dst)])
