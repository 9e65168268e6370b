"""scripts/presence_by_view.py on a checkpoint trained here for two steps and the simulator episodes it saw."""

import re
import subprocess
import sys
from pathlib import Path

import torch._dynamo  # noqa: F401  (AdamW imports it lazily; loading triton after MuJoCo's EGL context segfaults)
import uss_sim  # noqa: F401  (before anything imports mujoco: it selects the offscreen backend)
from uss_export.train_cli import main as train
from uss_sim.dataset_cli import main as sim_data

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "presence_by_view.py"


def test_presence_and_bearing_per_camera(tmp_path):
    data, ckpt = tmp_path / "data", tmp_path / "uss.pt"
    assert sim_data(["--out", str(data), "--split", "stt", "--episodes", "2", "--seed", "1", "--max-steps", "12"]) == 0
    assert (
        train(
            [
                "--data",
                str(data),
                "--out",
                str(ckpt),
                "--steps",
                "2",
                "--memory-length",
                "2",
                "--loss-steps",
                "2",
                "--no-progress",
            ]
        )
        == 0
    )
    done = subprocess.run(
        [sys.executable, str(SCRIPT), "--checkpoint", str(ckpt), "--data", str(data), "--per-episode", "4"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    front = next(line for line in done.stdout.splitlines() if "target front" in line)
    frames = int(re.search(r"(\d+) frames", front).group(1))
    assert 1 <= frames <= 8  # 4 drawn per episode, those with the target in view
    presence = [float(x) for x in re.search(r"presence \(([^)]*)\)", front).group(1).split(", ")]
    assert len(presence) == 3 and all(0.0 <= x <= 1.0 for x in presence)  # one per camera, probabilities
    assert re.search(r"no view > 0.5 on \d+%", front)
