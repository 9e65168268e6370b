"""A recipe run from nothing into one folder: data -> encoder -> base -> DAgger rounds -> export.

    OUT/data/          the teacher's episodes (uss-sim-data), one index per split
    OUT/vision/        the image encoder's released weights (encoder.pt)
    OUT/base/uss.pt    the first imitation stage, and its export base/uss-tiny.onnx for the first DAgger round
    OUT/dagger/        the base model's rollouts through a real uss-serve, labelled by the teacher
    OUT/final/uss.pt   the first round's stage (from base), on the teacher's episodes and those rollouts
    OUT/dagger2/       the final model's rollouts (its export final/uss-tiny.onnx drives), labelled the same way
    OUT/final2/uss.pt  the second round's stage (from final), on the teacher's episodes and the round's rollouts
    ...                and so on for every round of recipe.ROUNDS
    OUT/export/        the model to serve, from the last round's stage: MODEL.onnx, MODEL.text.onnx, MODEL.prompt.onnx
    OUT/recipe.json    the recipe as run; OUT/timings.tsv one line per stage (name, seconds)

Each stage leaves OUT/.done_<stage> when it finishes and is skipped on a rerun, so a stopped run resumes at the
stage it was in (a training stage from its last checkpoint). The simulator runs in its own processes
(uss-sim-data, uss-dagger): its offscreen renderer and torch stay apart.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from uss_serve.local_server import LocalServer
from uss_serve.model_config import get_config

from .exporter import build_model, export_model
from .mobilenet import LICENCE, mobilenet_v2_weights
from .recipe import ROUNDS, TRAINING_STAGES, DaggerRound, Recipe
from .trainer import StageRun, train_stage

STAGES = ("data", "vision", "base", *(name for round_ in ROUNDS for name in round_), "export")
# Each DAgger round's driver (the stage before it), and the round each later stage trains on (and starts from
# that round's driver).
ROUND_DRIVER = {rollouts: before for (rollouts, _), before in zip(ROUNDS, TRAINING_STAGES[:-1], strict=True)}
STAGE_ROUND = {stage: rollouts for rollouts, stage in ROUNDS}


@dataclass(frozen=True)
class Machine:
    """What the run may use here (not part of the recipe: the same recipe gives the same model anywhere)."""

    device: str = "cpu"  # where the training stages run (the simulator always runs on the CPU)
    threads: int = 2  # torch threads of the training stages, and uss-sim-data workers
    progress: bool = True


class Pipeline:
    def __init__(self, recipe: Recipe, out: Path, machine: Machine = Machine()):
        self.recipe, self.out, self.machine = recipe, out.resolve(), machine
        self.model_name = f"uss-{recipe.model}"
        self.image_size = get_config(recipe.model).image_size  # the data is rendered at the model's input size

    # --- paths ---------------------------------------------------------------------------------------------
    @property
    def cache(self) -> Path:
        return self.out / "cache"

    def checkpoint(self, stage: str) -> Path:
        return self.out / stage / "uss.pt"

    @property
    def served_model(self) -> Path:
        """The model to ship: OUT/export/uss-<config>.onnx (its text and prompt graphs beside it)."""
        return self.out / "export" / f"{self.model_name}.onnx"

    # --- running -------------------------------------------------------------------------------------------
    def run(self, until: str | None = None) -> Path:
        """Run every stage not done yet, in order, up to and including `until`; returns the served model path."""
        if until is not None and until not in STAGES:
            raise ValueError(f"until: expected one of {', '.join(STAGES)}, got {until!r}")
        self.out.mkdir(parents=True, exist_ok=True)
        self._write_recipe()
        for name in STAGES:
            self._stage(name, self._work(name))
            if name == until:
                break
        return self.served_model

    def _work(self, name: str) -> Callable[[], None]:
        if name in ("data", "vision", "export"):
            return getattr(self, name)
        if name in TRAINING_STAGES:
            return lambda: self.train(name)
        return lambda: self.dagger(name)

    def _write_recipe(self) -> None:
        """OUT/recipe.json; a folder started with another recipe is refused (its stages would not match)."""
        path = self.out / "recipe.json"
        mine = self.recipe.to_dict()
        if path.is_file() and json.loads(path.read_text()) != mine:
            raise ValueError(f"{self.out} holds a run of another recipe ({path}); use another folder")
        path.write_text(json.dumps(mine, indent=1))

    def _stage(self, name: str, work: Callable[[], None]) -> None:
        done = self.out / f".done_{name}"
        if done.exists():
            print(f"uss-train: {name} done before, skipped", file=sys.stderr)
            return
        print(f"uss-train: {name}", file=sys.stderr)
        start = time.perf_counter()
        work()
        seconds = time.perf_counter() - start
        with (self.out / "timings.tsv").open("a") as f:
            f.write(f"{name}\t{seconds:.0f}\n")
        done.touch()

    def _progress_flag(self) -> list[str]:
        return [] if self.machine.progress else ["--no-progress"]

    # --- stages --------------------------------------------------------------------------------------------
    def data(self) -> None:
        eps = self.recipe.episodes
        for split in ("stt", "dt", "at"):
            count = getattr(eps, split)
            if count == 0:
                continue
            args = ["--out", str(self.out / "data"), "--split", split, "--episodes", str(count)]
            args += ["--seed", str(eps.seed), "--max-steps", str(eps.max_steps), "--noise", str(eps.noise)]
            args += ["--image-size", str(self.image_size), "--workers", str(max(1, self.machine.threads))]
            args += self._progress_flag()
            _run_module("uss_sim.dataset_cli", args)

    def vision(self) -> None:
        """The image encoder's weights, OUT/vision/encoder.pt: the released ImageNet MobileNetV2 weights for a
        MobileNetV2 trunk. A PE-ViT config starts from the checkpoints named at export (`uss-export
        --vision-ckpt`), not from this stage."""
        if get_config(self.recipe.model).vision.kind != "mobilenet-v2":
            return
        encoder = self.out / "vision" / "encoder.pt"
        weights = mobilenet_v2_weights(_weights_cache())
        encoder.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(weights, encoder)
        print(f"uss-train: image encoder weights {weights.name} ({LICENCE})", file=sys.stderr)

    def train(self, stage: str) -> None:
        encoder = self.out / "vision" / "encoder.pt"
        rollouts = STAGE_ROUND.get(stage)  # None for base
        run = StageRun(
            out=self.checkpoint(stage),
            data=(self.out / "data",) if rollouts is None else (self.out / "data", self.out / rollouts),
            cache=self.cache,
            init=None if rollouts is None else self.checkpoint(ROUND_DRIVER[rollouts]),
            vision_checkpoint=encoder if stage == "base" and encoder.is_file() else None,
            device=self.machine.device,
            threads=self.machine.threads,
            progress=self.machine.progress,
        )
        train_stage(self.recipe, stage, run)

    def dagger(self, name: str) -> None:
        """A DAgger round: the previous stage's model, exported and served, drives; the teacher labels every state
        it reaches. The rollouts go to OUT/NAME."""
        driver = ROUND_DRIVER[name]
        model = self.out / driver / f"{self.model_name}.onnx"
        self._export(self.checkpoint(driver), model)
        round_: DaggerRound = getattr(self.recipe, name)
        with LocalServer(model, log=self.out / name / "serve.log") as server:
            jobs = []
            for split in ("dt", "stt", "at"):  # dt (the largest) beside the others: two streams, two cores
                count = getattr(round_, split)
                if count == 0:
                    continue
                args = ["--server", server.ws_url, "--out", str(self.out / name), "--split", split]
                args += ["--episodes", str(count), "--seed", str(round_.seed)]
                args += ["--max-steps", str(self.recipe.episodes.max_steps), "--image-size", str(self.image_size)]
                args += self._progress_flag()
                jobs.append(args)
            _run_modules_two_at_a_time("uss_export.dagger", jobs)

    def export(self) -> None:
        self._export(self.checkpoint(TRAINING_STAGES[-1]), self.served_model)

    def _export(self, checkpoint: Path, out: Path) -> None:
        model, provenance = build_model("", str(checkpoint))
        export_model(model, out, provenance)


def _weights_cache() -> Path:
    """Where downloaded encoder weights are kept between runs: $XDG_CACHE_HOME/uss-serve (~/.cache/uss-serve)."""
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "uss-serve"


def _run_module(module: str, args: list[str]) -> None:
    # -P: the working directory stays off sys.path, so that run from a checkout the installed packages are
    # imported, not the source folders beside them (uss_serve/ there has no built Rust extension).
    result = subprocess.run([sys.executable, "-P", "-m", module, *args])
    if result.returncode != 0:
        raise RuntimeError(f"{module} {' '.join(args)} failed with exit status {result.returncode}")


def _run_modules_two_at_a_time(module: str, jobs: list[list[str]]) -> None:
    """The first job in the background, the others one after another beside it (two processes at most)."""
    if not jobs:
        return
    first = subprocess.Popen([sys.executable, "-P", "-m", module, *jobs[0]])
    try:
        for args in jobs[1:]:
            _run_module(module, args)
    finally:
        status = first.wait()
    if status != 0:
        raise RuntimeError(f"{module} {' '.join(jobs[0])} failed with exit status {status}")
