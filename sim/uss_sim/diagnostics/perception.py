"""`uss-sim-diagnose perception`: what a model perceives, measured on recorded frames before any closed loop.

    uss-sim-data --out heldout --split dt --episodes 16 --seed 1100000
    uss-sim-diagnose perception --model uss.onnx --data heldout --prompt box --out perception_box

Each episode of DATA (uss-sim-data's format: frames, per-view visibility and person segmentation) is replayed
through the server's own session state (`uss_serve.track_state.TrackState`, the code a served session runs,
in process): the episode's prompt on its first frame, then every later frame as a step. Per view (front,
left, right) and per split it reports:

- **presence**: AUROC of the presence probability against the data's visibility label, and recall and
  precision at the server's threshold of 0.5 (below it in every view, a served model falls back);
- **re-identification**: over the frames where a view shows the target and at least one other person, how
  often the target's best token scores above every other person's best token. The score is the model's own
  per-token target logit (`target_logits`) where the model has a target head, else the cosine of each frame
  token to the prompt's template (the prompt mask's mean frame token on the first frame): what a model without
  the head could read off its tokens. With a twin present (AT) this is the prompt's identity, without (DT)
  its appearance.

And per split, over the frames where the front camera shows the target, what the **plan** reads of the two things
the velocity rule turns into a command: the correlation and slope (least squares, plan on truth) of the last
waypoint's bearing against the target's bearing (the yaw rate), and of the first waypoint's forward offset against
the teacher's label (the forward speed). A slope well under 1 is a plan that turns and speeds up by less than it
should.

The teacher drove these frames, so they are the states a good follower is in; a model's own rollouts differ.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from uss_client import protocol as P

from uss_serve.engine import Engine
from uss_serve.prompt_encoding import parse_prompt
from uss_serve.step_parsing import StepRequest
from uss_serve.tokenizer import ClipTokenizer
from uss_serve.track_state import TrackState
from uss_serve.velocity import VelocityLimits

from ..agreement import correlation_and_slope
from ..dataset import load_episode
from ..geometry import VIEW_NAMES, world_to_robot_xy
from .reporting import add_report_parser, measure_and_report

# Its line in uss-sim-diagnose --help.
SUMMARY = "presence, re-identification and the plan's readings per view on recorded frames, before any closed loop"
NAME = "perception"
PERSON_TOKEN_COVER = 0.25  # a token is a person's when that person covers at least this share of its patch
MIN_PERSON_PIXELS = 20  # people smaller than this in a view (at 128 px) are not counted as in view


@dataclass
class ViewTally:
    """Per split and view: presence scores against visibility, and re-identification outcomes."""

    presence: list[float] = field(default_factory=list)
    visible: list[bool] = field(default_factory=list)
    reid_first: int = 0  # frames where the target's best token beat every other person's
    reid_frames: int = 0  # frames with the target and at least one other person in view


@dataclass
class PlanTally:
    """Per split, over frames where the front camera shows the target: the plan's readings and the truth."""

    bearing: list[tuple[float, float]] = field(default_factory=list)  # (plan's last waypoint, target), radians
    forward: list[tuple[float, float]] = field(default_factory=list)  # (plan's w_0.x, label's w_0.x), metres

    def add(self, episode: dict, t: int, waypoints: np.ndarray) -> None:
        """Frame t of `episode` and the plan [m, 2] the model made there."""
        truth = target_bearing(episode["robot_pose"][t], episode["target_pose"][t])
        self.bearing.append((float(np.arctan2(waypoints[-1, 1], waypoints[-1, 0])), truth))
        self.forward.append((float(waypoints[0, 0]), float(episode["waypoints"][t, 0, 0])))

    def row(self, split: str) -> dict:
        (bearing_r, bearing_slope), (forward_r, forward_slope) = agreement(self.bearing), agreement(self.forward)
        return {
            "split": split,
            "frames": len(self.bearing),
            "bearing_correlation": bearing_r,
            "bearing_slope": bearing_slope,
            "forward_correlation": forward_r,
            "forward_slope": forward_slope,
        }


def agreement(pairs: list[tuple[float, float]]) -> tuple[float | None, float | None]:
    """(correlation, slope of estimate on truth) of (estimate, truth) pairs; None where they cannot be had."""
    if len(pairs) < 3:
        return None, None
    estimate, truth = np.asarray(pairs, np.float64).T
    return correlation_and_slope(estimate, truth)


def target_bearing(robot_pose: np.ndarray, target_pose: np.ndarray) -> float:
    """The target's bearing in the robot frame (radians, +left, in (-pi, pi]) from world poses (x, y, yaw)."""
    x, y = world_to_robot_xy(np.asarray(robot_pose, np.float64), np.asarray(target_pose[:2], np.float64))
    return float(np.arctan2(y, x))


def auroc(scores: np.ndarray, labels: np.ndarray) -> float | None:
    """Area under the ROC curve (ties counted half); None when one class is absent."""
    labels = labels.astype(bool)
    pos, neg = int(labels.sum()), int((~labels).sum())
    if pos == 0 or neg == 0:
        return None
    order = np.argsort(scores, kind="mergesort")
    ranks = np.empty(len(scores))
    ranks[order] = np.arange(1, len(scores) + 1)
    for value in np.unique(scores):  # average ranks of ties
        tied = scores == value
        ranks[tied] = ranks[tied].mean()
    return float((ranks[labels].sum() - pos * (pos + 1) / 2) / (pos * neg))


def episode_prompt(episode: dict, kind: str) -> dict:
    """The episode's recorded first-frame prompt as a protocol prompt."""
    view = int(episode["prompt_view"])
    if kind == "text":
        return P.text_prompt(str(episode["prompt_text"]))
    if kind == "box":
        return P.box_prompt(*episode["prompt_box"].astype(float).tolist(), view=view)
    if kind == "point":
        return P.point_prompt(*episode["prompt_point"].astype(float).tolist(), view=view)
    if kind == "mask":
        return P.mask_prompt(episode["prompt_mask"].astype(np.uint8), view=view)
    raise ValueError(f"--prompt: expected one of {', '.join(P.PROMPT_TYPES)}, got {kind!r}")


def person_tokens(people: np.ndarray, grid: int) -> dict[int, np.ndarray]:
    """Per person index (0 = the target) in one view's segmentation (uint8 [h, w], index + 1): the token
    indices it covers by at least PERSON_TOKEN_COVER (at least its best-covered token)."""
    h, w = people.shape
    out = {}
    for value in np.unique(people):
        if value == 0:
            continue
        mask = people == value
        if mask.sum() < MIN_PERSON_PIXELS:
            continue
        cover = mask.reshape(grid, h // grid, grid, w // grid).mean(axis=(1, 3)).reshape(-1)
        tokens = np.flatnonzero(cover >= PERSON_TOKEN_COVER)
        out[int(value) - 1] = tokens if len(tokens) else np.array([int(cover.argmax())])
    return out


class Replay:
    """One model's session state, stepped over recorded episodes as a served session would be."""

    def __init__(self, engine: Engine):
        self.engine = engine
        self.tokenizer = ClipTokenizer(context_length=engine.config.text.context_length)
        self.has_target_head = "target_logits" in engine.step_outputs

    def episode(self, episode: dict, kind: str, every: int):
        """Yield (frame index, presence [v], token scores [v, p], waypoints [m, 2]) for frames 1, 1 + every, ..."""
        cfg = self.engine.config
        state = TrackState(self.engine, VelocityLimits())
        spec = parse_prompt(episode_prompt(episode, kind), cfg.views, self.tokenizer, cfg.max_text_nouns)
        frames = episode["frames"]
        state.open(spec, StepRequest(list(frames[0]), 0.0, 0, None), episode["intrinsics"], episode["poses"])
        template = None if self.has_target_head else self._template(episode, state)
        for t in range(1, len(frames)):
            request = StepRequest(list(frames[t]), 0.1 * t, t, state.epoch)
            prepared = state.prepare(request)
            outputs = self.engine.step(prepared.feeds)
            state.finish(prepared, outputs, 0.0)
            if (t - 1) % every:
                continue
            presence = 1.0 / (1.0 + np.exp(-outputs["presence_logits"][0].astype(np.float64)))
            if template is None:
                scores = outputs["target_logits"][0]  # [v, p]
            else:
                tokens = outputs["frame_tokens"][0]  # [v, p, c]
                tokens = tokens / np.linalg.norm(tokens, axis=-1, keepdims=True).clip(1e-9)
                scores = tokens @ template  # [v, p]
            yield t, presence, scores, outputs["waypoints"][0]

    def _template(self, episode: dict, state: TrackState) -> np.ndarray:
        """The prompt mask's mean frame token on the first frame, unit length [c]."""
        cfg = self.engine.config
        view = int(episode["prompt_view"])
        tokens = state.unprompted_frame_tokens()[view]  # [p, c] of the first frames, just opened
        grid = cfg.grid
        mask = episode["people"][0, view] == 1
        h, w = mask.shape
        cover = mask.reshape(grid, h // grid, grid, w // grid).mean(axis=(1, 3)).reshape(-1)
        template = (tokens * cover[:, None]).sum(0) / max(cover.sum(), 1e-9)
        return template / max(np.linalg.norm(template), 1e-9)


def measure(model: Path, data: Path, kind: str, every: int, progress: bool = True) -> dict:
    """The report of the module docstring for one model and prompt type over the episodes of `data`."""
    engine = Engine(model, threads=2)
    replay = Replay(engine)
    grid = engine.config.grid
    tallies: dict[tuple[str, int], ViewTally] = {}
    plans: dict[str, PlanTally] = {}
    files = sorted(data.glob("*.npz"))
    if not files:
        raise FileNotFoundError(f"--data: no episodes (*.npz) in {data} (record some with uss-sim-data)")
    started = time.perf_counter()
    for i, path in enumerate(files):
        episode = load_episode(path)
        split = episode["meta"]["split"]
        for t, presence, scores, waypoints in replay.episode(episode, kind, every):
            if episode["visibility"][t, 0]:
                plans.setdefault(split, PlanTally()).add(episode, t, waypoints)
            for v in range(engine.config.views):
                tally = tallies.setdefault((split, v), ViewTally())
                tally.presence.append(float(presence[v]))
                tally.visible.append(bool(episode["visibility"][t, v]))
                people = person_tokens(episode["people"][t, v], grid)
                if 0 in people and len(people) > 1 and episode["visibility"][t, v]:
                    best = {k: float(scores[v][tokens].max()) for k, tokens in people.items()}
                    tally.reid_frames += 1
                    tally.reid_first += int(all(best[0] > s for k, s in best.items() if k != 0))
        if progress:
            print(f"  {i + 1}/{len(files)} episodes ({time.perf_counter() - started:.0f} s)", file=sys.stderr)
    return summarise(tallies, plans, model, kind, replay.has_target_head)


def summarise(
    tallies: dict[tuple[str, int], ViewTally], plans: dict[str, PlanTally], model: Path, kind: str, has_head: bool
) -> dict:
    rows = []
    for (split, v), tally in sorted(tallies.items()):
        p, y = np.asarray(tally.presence), np.asarray(tally.visible)
        called = p >= 0.5
        rows.append(
            {
                "split": split,
                "view": VIEW_NAMES[v],
                "frames": len(p),
                "visible": int(y.sum()),
                "presence_auroc": auroc(p, y),
                "recall": float(called[y].mean()) if y.any() else None,
                "precision": float(y[called].mean()) if called.any() else None,
                "reid_frames": tally.reid_frames,
                "reid_rank1": tally.reid_first / tally.reid_frames if tally.reid_frames else None,
            }
        )
    plan_rows = [plan.row(split) for split, plan in sorted(plans.items())]
    score = "target_logits" if has_head else "cosine to the prompt template"
    return {"model": model.name, "prompt": kind, "reid_score": score, "rows": rows, "plan": plan_rows}


def markdown(report: dict) -> str:
    def f(x) -> str:
        return "—" if x is None else f"{x:.2f}"

    lines = [
        f"Perception of {report['model']}, {report['prompt']} prompts (re-identification by {report['reid_score']})",
        "",
        "| split | view | frames | visible | presence AUROC | recall @0.5 | precision @0.5 | re-id frames | rank-1 |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in report["rows"]:
        lines.append(
            f"| {r['split']} | {r['view']} | {r['frames']} | {r['visible']} | {f(r['presence_auroc'])} | "
            f"{f(r['recall'])} | {f(r['precision'])} | {r['reid_frames']} | {f(r['reid_rank1'])} |"
        )
    lines += [
        "",
        "What the plan reads where the front camera shows the target (correlation / slope against the truth)",
        "",
        "| split | frames | last waypoint's bearing (yaw rate) | first waypoint's forward offset (speed) |",
        "| --- | --- | --- | --- |",
    ]
    for r in report["plan"]:
        lines.append(
            f"| {r['split']} | {r['frames']} | {f(r['bearing_correlation'])} / {f(r['bearing_slope'])} | "
            f"{f(r['forward_correlation'])} / {f(r['forward_slope'])} |"
        )
    return "\n".join(lines) + "\n"


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = add_report_parser(subparsers, NAME, SUMMARY, __doc__)
    p.add_argument("--model", type=Path, required=True, help="the main ONNX file of a uss-export model")
    p.add_argument("--data", type=Path, required=True, help="a uss-sim-data folder (held-out seeds)")
    p.add_argument("--prompt", choices=P.PROMPT_TYPES, default="box", help="prompt type given on the first frame")
    p.add_argument("--every", type=int, default=2, help="measure every N-th frame (all are stepped)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(run=run)
    return p


def run(args: argparse.Namespace) -> int:
    if args.every < 1:
        print(f"uss-sim-diagnose perception: error: --every: expected >= 1, got {args.every}", file=sys.stderr)
        return 2
    progress = not args.no_progress
    return measure_and_report(
        NAME, lambda: measure(args.model, args.data, args.prompt, args.every, progress=progress), markdown, args.out
    )
