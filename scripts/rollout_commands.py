"""How the commands a served model drove in its DAgger rollouts compare with the teacher's from the same states.

    python scripts/rollout_commands.py DAGGER_DIR [DAGGER_DIR ...]

uss-dagger records, at every state the served model reached, the command it drove (`commands`) and the one the
teacher would have given there (`teacher_commands`), both robot frame (vx, vy m/s, yaw rate rad/s). Per folder
this prints the episodes' outcomes and median length, per axis the correlation, the means and the mean
magnitudes of the two, and then the yaw rate split by where the target is: in the front camera, only in a side
camera, or in none, with the share of frames where the model turns the teacher's way (the two yaw rates' signs
agree; a rate of exactly 0 agrees with none). docs/ARCHITECTURE.md quotes it in "History dropout" and "The
target in a side camera, from the start of training".
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

import numpy as np

AXES = ("vx", "vy", "yaw rate")
SEEN = ("front", "side only", "none")


def load(folder: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[int], Counter]:
    """(driven [N, 3], teacher [N, 3], where the target is seen [N] (index into SEEN), lengths, outcomes)."""
    driven, teacher, seen, lengths, outcomes = [], [], [], [], Counter()
    episodes = sorted(folder.glob("*.npz"))
    if not episodes:
        raise SystemExit(f"rollout_commands: no episodes (*.npz) in {folder}")
    for path in episodes:
        with np.load(path, allow_pickle=False) as z:
            if "teacher_commands" not in z.files:
                raise SystemExit(f"rollout_commands: {path} has no teacher_commands (not a uss-dagger episode)")
            driven.append(z["commands"].astype(np.float64))
            teacher.append(z["teacher_commands"].astype(np.float64))
            visible = z["visibility"].astype(bool)  # [T, views], view 0 is the front camera
            seen.append(np.where(visible[:, 0], 0, np.where(visible.any(1), 1, 2)))
            outcomes[json.loads(str(z["meta"])).get("outcome", {}).get("outcome", "unknown")] += 1
        lengths.append(len(driven[-1]))
    return np.concatenate(driven), np.concatenate(teacher), np.concatenate(seen), lengths, outcomes


def correlation(a: np.ndarray, b: np.ndarray) -> float:
    """Pearson's r, nan where either side is constant."""
    if len(a) < 2 or a.std() == 0 or b.std() == 0:
        return float("nan")
    return float(np.corrcoef(a, b)[0, 1])


def same_sign(a: np.ndarray, b: np.ndarray) -> float:
    """Share of the pairs whose signs agree (0 has the sign of neither side)."""
    return float(np.mean(np.sign(a) * np.sign(b) > 0))


def report(folder: Path) -> list[str]:
    driven, teacher, seen, lengths, outcomes = load(folder)
    lines = [
        f"{folder}: {len(lengths)} episodes, median {int(np.median(lengths))} steps, "
        f"outcomes {dict(sorted(outcomes.items()))}"
    ]
    lines.append("  axis      corr   mean (model / teacher)   mean |.| (model / teacher)")
    for i, axis in enumerate(AXES):
        lines.append(
            f"  {axis:<9} {correlation(driven[:, i], teacher[:, i]):5.2f}   "
            f"{driven[:, i].mean():6.2f} / {teacher[:, i].mean():5.2f}          "
            f"{np.abs(driven[:, i]).mean():5.2f} / {np.abs(teacher[:, i]).mean():5.2f}"
        )
    lines.append("  yaw rate by where the target is: frames, corr, mean |.| (model / teacher), same sign")
    for k, name in enumerate(SEEN):
        rows = seen == k
        if rows.any():
            lines.append(
                f"    {name:<10} {int(rows.sum()):6d}  {correlation(driven[rows, 2], teacher[rows, 2]):5.2f}  "
                f"{np.abs(driven[rows, 2]).mean():5.2f} / {np.abs(teacher[rows, 2]).mean():5.2f}  "
                f"{same_sign(driven[rows, 2], teacher[rows, 2]):5.2f}"
            )
    return lines


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folders", nargs="+", type=Path, help="uss-dagger output folders")
    for folder in p.parse_args().folders:
        print("\n".join(report(folder)))


if __name__ == "__main__":
    main()
