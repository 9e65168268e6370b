"""`uss-sim-data` keeps its index current and continues a stopped run instead of redoing it."""

import json

import pytest
from uss_sim.dataset_cli import main as sim_data_main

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
        sim_data_main(["--out", str(tmp_path), "--episodes", "1", *ARGS, "--image-size", "48"])
