"""Closed-loop evaluation: run a policy on a split's episodes and score them the EVT-Bench way.

Episode i of a run with seed S is episode seed S + i of the split, so a run is deterministic for its seed
(given a deterministic policy: the teacher, CSRT and still are; a server is as deterministic as its model).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

from tqdm import tqdm

from .agreement import CommandAgreement
from .metrics import EpisodeResult, SplitMetrics, aggregate
from .policies import Policy
from .report_files import write_report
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


@dataclass
class EvalReport:
    """One uss-eval run's results and what it ran: rendered as a markdown table and written as NAME.md/.json."""

    results: list[EpisodeResult]
    metrics: SplitMetrics
    policy: str
    split: str
    prompt: str
    views: int
    agreement: CommandAgreement | None = None  # with --compare-teacher

    def table(self) -> str:
        """A markdown report: the split's SR/TR/CR, one row per episode, and the command agreement if any."""
        m, views = self.metrics, self.views
        lines = [
            f"# uss-eval: {self.policy} on {self.split.upper()} with {self.prompt} prompts "
            f"({views} view{'s' if views > 1 else ''})",
            "",
            "| split | prompt | policy | episodes | SR % | SR 95% interval | TR % | CR % |",
            "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: |",
            f"| {self.split} | {self.prompt} | {self.policy} | {m.episodes} | {m.sr:.1f} | "
            f"{m.sr_ci95[0]:.0f}-{m.sr_ci95[1]:.0f} | {m.tr:.1f} | {m.cr:.1f} |",
            "",
            "outcomes: " + ", ".join(f"{k} {v}" for k, v in m.outcomes.items()),
            "",
            "| episode seed | outcome | steps | following steps | TR % |",
            "| ---: | --- | ---: | ---: | ---: |",
        ]
        for r in self.results:
            lines.append(f"| {r.seed} | {r.outcome} | {r.steps} | {r.following_steps} | {100 * r.tracking_rate:.1f} |")
        if self.agreement is not None and self.agreement.steps:
            lines += ["", self.agreement.format().rstrip("\n")]
        return "\n".join(lines) + "\n"

    def write(self, path: str | Path) -> tuple[Path, Path]:
        """Write NAME.md (the table) and NAME.json (the same numbers, machine-readable)."""
        report = {
            "policy": self.policy,
            "split": self.split,
            "prompt": self.prompt,
            "views": self.views,
            "metrics": asdict(self.metrics),
            "episodes": [asdict(r) for r in self.results],
        }
        if self.agreement is not None and self.agreement.steps:
            report["teacher_agreement"] = self.agreement.summary()
        return write_report(path, self.table(), report)
