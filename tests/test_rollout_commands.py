"""scripts/rollout_commands.py: the served model's commands against the teacher's, per axis and by where the
target is seen, on uss-dagger-shaped episodes made here."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "rollout_commands.py"


def _episode(path: Path, outcome: str, rng: np.random.Generator, t: int = 30) -> None:
    teacher = rng.uniform(-1, 1, (t, 3))
    driven = teacher.copy()
    visibility = np.zeros((t, 3), bool)
    visibility[:10, 0] = True  # front camera: the model turns as the teacher does
    visibility[10:20, 1] = True  # a side camera only: the model does not turn at all
    driven[10:20, 2] = 0.0
    meta = {"outcome": {"outcome": outcome, "steps": t}}
    np.savez(
        path,
        commands=driven.astype(np.float32),
        teacher_commands=teacher.astype(np.float32),
        visibility=visibility,
        meta=np.array(json.dumps(meta)),
    )


def test_axes_and_visibility_split(tmp_path):
    rng = np.random.default_rng(0)
    for i, outcome in enumerate(("lost", "success", "lost")):
        _episode(tmp_path / f"dt_{i:06d}.npz", outcome, rng)
    done = subprocess.run(
        [sys.executable, str(SCRIPT), str(tmp_path)], capture_output=True, text=True, timeout=120, check=True
    )
    lines = done.stdout.splitlines()
    assert "3 episodes, median 30 steps, outcomes {'lost': 2, 'success': 1}" in lines[0]
    rows = {line.split()[0]: line.split() for line in lines[2:4]}
    assert float(rows["vx"][1]) == 1.0 and float(rows["vy"][1]) == 1.0
    # frames, corr, model / teacher, same sign
    by_view = {" ".join(line.split()[:-6]): line.split()[-6:] for line in lines[6:]}
    assert by_view["front"][0] == "30" and float(by_view["front"][1]) == 1.0 and float(by_view["front"][5]) == 1.0
    assert by_view["side only"][0] == "30" and by_view["side only"][1] == "nan"  # a constant zero yaw rate
    assert float(by_view["side only"][2]) == 0.0 < float(by_view["side only"][4])
    assert float(by_view["side only"][5]) == 0.0  # not turning agrees with neither way
    assert by_view["none"][0] == "30"


def test_a_folder_without_rollouts_is_a_clear_error(tmp_path):
    done = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert done.returncode != 0 and "no episodes (*.npz)" in done.stderr
