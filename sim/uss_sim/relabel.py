"""`uss-sim-relabel`: bring episodes recorded before session 4 up to the teacher's current labels.

The teacher's last waypoint now points at the target's current bearing (`teacher.face_target`). That rule
needs only the robot and target poses every episode stores, so old episodes need not be regenerated: the
relabelled waypoints are exactly what the current teacher says in the stored states (the states themselves
stay those of the teacher that drove them). Frames, poses and everything else are copied unchanged; the
index files come along, and each episode's meta records the relabelling.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .control import waypoints_to_velocity
from .dataset import write_episode
from .geometry import world_to_robot_xy
from .teacher import face_target


def relabel_episode(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The episode's arrays (as `np.load` gives them) with the last waypoint of every step facing the target."""
    out = dict(arrays)
    wp = arrays["waypoints"].astype(np.float64)
    commands = arrays["teacher_commands"].copy()
    for t in range(len(wp)):
        target = world_to_robot_xy(arrays["robot_pose"][t].astype(np.float64),
                                   arrays["target_pose"][t, :2][None].astype(np.float64))[0]  # fmt: skip
        wp[t] = face_target(wp[t], target)
        commands[t] = waypoints_to_velocity(wp[t])
    out["waypoints"] = wp.astype(arrays["waypoints"].dtype)
    out["teacher_commands"] = commands
    meta = json.loads(str(arrays["meta"]))
    meta["relabelled"] = "last waypoint faces the target (uss-sim-relabel)"
    out["meta"] = np.str_(json.dumps(meta))
    return out


def relabel_folder(src: str | Path, dst: str | Path, progress: bool = True) -> list[Path]:
    """Relabel every episode listed in `src`'s index files into `dst` (created); returns the written files."""
    src, dst = Path(src), Path(dst)
    indexes = sorted(src.glob("index_*.json"))
    if not indexes:
        raise FileNotFoundError(f"{src}: no index_<split>.json (expected a uss-sim-data or uss-dagger folder)")
    if src.resolve() == dst.resolve():
        raise ValueError("--out must differ from the source folder (episodes are rewritten, not edited in place)")
    files = [e["file"] for index in indexes for e in json.loads(index.read_text())["episodes"]]
    written = []
    for name in tqdm(files, desc="uss-sim-relabel", unit="episode", disable=not progress):
        with np.load(src / name, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
        written.append(write_episode(dst / name, relabel_episode(arrays)))
    dst.mkdir(parents=True, exist_ok=True)  # also when the index lists no episodes
    for index in indexes:
        shutil.copy(index, dst / index.name)
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="uss-sim-relabel", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)  # fmt: skip
    parser.add_argument("src", type=Path, help="dataset folder (uss-sim-data or uss-dagger output)")
    parser.add_argument("--out", required=True, type=Path, help="folder for the relabelled episodes")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    try:
        written = relabel_folder(args.src, args.out, progress=not args.no_progress)
    except (FileNotFoundError, ValueError) as exc:
        parser.error(str(exc))
    print(f"uss-sim-relabel: wrote {len(written)} episodes to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
