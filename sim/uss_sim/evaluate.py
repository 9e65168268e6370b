"""Closed-loop evaluation: run a policy on a split's episodes and score them the EVT-Bench way.

Episode i of a run with seed S is episode seed S + i of the split, so a run is deterministic for its seed
(given a deterministic policy: the teacher, CSRT and still are; a server is as deterministic as its model).
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

from tqdm import tqdm

from .agreement import CommandAgreement
from .metrics import EpisodeResult, SplitMetrics, aggregate
from .policies import Policy
from .sim_robot import SimRobot
from .video import VideoRecorder


def run_episode(
    robot: SimRobot,
    policy: Policy,
    seed: int,
    split: str,
    prompt: str,
    recorder: VideoRecorder | None = None,
    agreement: CommandAgreement | None = None,
) -> EpisodeResult:
    robot.reset(seed, split)
    policy.start(robot, prompt)
    try:
        while not robot.done:
            action = policy.act(robot)
            if recorder is not None:
                recorder.add(robot, action)
            if agreement is not None:
                agreement.add(robot, action.command)
            robot.apply(*action.command)
        if recorder is not None:
            recorder.add(robot, None)
    finally:
        policy.close()
    return robot.result()


def run_split(
    robot: SimRobot,
    policy: Policy,
    split: str,
    prompt: str,
    episodes: int,
    seed: int,
    video: str | Path | None = None,
    progress: bool = True,
    agreement: CommandAgreement | None = None,
) -> list[EpisodeResult]:
    """Run `episodes` episodes; the first one is recorded to `video` when given; every step's command is
    compared with the teacher's when `agreement` is given."""
    if not (isinstance(episodes, int) and episodes > 0):
        raise ValueError(f"episodes must be a positive int, got {episodes!r}")
    results = []
    bar = tqdm(range(episodes), desc=f"{policy.name} {split}/{prompt}", unit="ep", disable=not progress)
    for i in bar:
        recorder = VideoRecorder(prompt, policy.name) if video is not None and i == 0 else None
        r = run_episode(robot, policy, seed + i, split, prompt, recorder, agreement)
        if recorder is not None:
            recorder.write(video)
        results.append(r)
        m = aggregate(results)
        bar.set_postfix(SR=f"{m.sr:.0f}", TR=f"{m.tr:.0f}", CR=f"{m.cr:.0f}", last=r.outcome)
    return results


def format_table(
    results: list[EpisodeResult],
    metrics: SplitMetrics,
    policy: str,
    split: str,
    prompt: str,
    views: int,
    agreement: CommandAgreement | None = None,
) -> str:
    """A markdown report: the split's SR/TR/CR and one row per episode."""
    lines = [
        f"# uss-eval: {policy} on {split.upper()} with {prompt} prompts ({views} view{'s' if views > 1 else ''})",
        "",
        "| split | prompt | policy | episodes | SR % | TR % | CR % |",
        "| --- | --- | --- | ---: | ---: | ---: | ---: |",
        f"| {split} | {prompt} | {policy} | {metrics.episodes} "
        f"| {metrics.sr:.1f} | {metrics.tr:.1f} | {metrics.cr:.1f} |",
        "",
        "outcomes: " + ", ".join(f"{k} {v}" for k, v in metrics.outcomes.items()),
        "",
        "| episode seed | outcome | steps | following steps | TR % |",
        "| ---: | --- | ---: | ---: | ---: |",
    ]
    for r in results:
        lines.append(f"| {r.seed} | {r.outcome} | {r.steps} | {r.following_steps} | {100 * r.tracking_rate:.1f} |")
    if agreement is not None and agreement.steps:
        lines += ["", agreement.format().rstrip("\n")]
    return "\n".join(lines) + "\n"


def write_report(
    path: str | Path,
    results: list[EpisodeResult],
    metrics: SplitMetrics,
    policy: str,
    split: str,
    prompt: str,
    views: int,
    agreement: CommandAgreement | None = None,
) -> tuple[Path, Path]:
    """Write NAME.md (the table) and NAME.json (the same numbers, machine-readable)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    md = path.with_suffix(".md")
    md.write_text(format_table(results, metrics, policy, split, prompt, views, agreement))
    js = path.with_suffix(".json")
    js.write_text(
        json.dumps(
            {
                "policy": policy,
                "split": split,
                "prompt": prompt,
                "views": views,
                "metrics": asdict(metrics),
                "episodes": [asdict(r) for r in results],
                **({"teacher_agreement": agreement.summary()} if agreement is not None and agreement.steps else {}),
            },
            indent=1,
        )
    )
    return md, js
