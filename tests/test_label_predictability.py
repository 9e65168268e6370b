"""scripts/label_predictability.py: on episodes whose labels are a function of the previous command, the fit
given that command explains them and the target's position does not."""

import subprocess
import sys
from pathlib import Path

import numpy as np

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "label_predictability.py"


def test_the_previous_command_explains_labels_made_from_it(tmp_path):
    rng = np.random.default_rng(0)
    for i in range(10):
        t = 40
        commands = rng.uniform(-1, 1, (t, 3))
        last = np.concatenate([np.zeros((1, 3)), commands[:-1]])
        steps = np.arange(1, 11)[None, :, None] * 0.5  # 10 waypoints, 0.5 s apart: driving the last command on
        waypoints = steps * last[:, None, :2]
        np.savez(
            tmp_path / f"dt_{i:06d}.npz",
            robot_pose=np.zeros((t, 3)),
            commands=commands,
            target_pose=np.concatenate([rng.uniform(1, 3, (t, 2)), np.zeros((t, 1))], 1),
            waypoints=waypoints.astype(np.float32),
        )
    done = subprocess.run(
        [sys.executable, str(SCRIPT), "--data", str(tmp_path)], capture_output=True, text=True, timeout=120, check=True
    )
    rows = {line.rsplit(None, 1)[0].strip(): float(line.rsplit(None, 1)[1]) for line in done.stdout.splitlines()[1:]}
    assert rows["last command"] < 1e-6 < rows["best constant plan (median)"]
    assert rows["target position (this frame)"] > 0.5 * rows["best constant plan (median)"]
