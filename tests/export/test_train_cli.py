"""`uss-train --recipe`: the whole recipe from nothing at the debug recipe's sizes, as a user runs it (a real
process, the simulator in its own processes, a real uss-serve for the DAgger round), resumed without redoing
a stage, and recipes as data: listed, shown with overrides, refused with the field named (the rerun and
these checks call the CLI's main() in-process)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from uss_export.pipeline import STAGES

from uss_serve.engine import Engine


def uss_train(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "uss_export.train_cli", *args]
    return subprocess.run(command, capture_output=True, text=True, timeout=timeout)


@pytest.fixture
def uss_train_main(capsys):
    """`uss-train ARGS` as `main(ARGS)` in the test process, for a rerun and the checks of its arguments: the same
    code without a Python process (and a torch import) per call. Returns a CompletedProcess."""
    from uss_export.train_cli import main

    def run(*args: str) -> subprocess.CompletedProcess:
        capsys.readouterr()
        try:
            code = main(list(args))
        except SystemExit as exc:  # argparse's refusals exit with 2
            code = exc.code
        out = capsys.readouterr()
        return subprocess.CompletedProcess(["uss-train", *args], code, out.out, out.err)

    return run


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("recipe") / "run"
    result = uss_train("--recipe", "debug", "--out", str(out), "--no-progress", "--threads", "1")
    assert result.returncode == 0, result.stderr[-3000:]
    return out, result


def test_every_stage_runs_and_the_model_serves(run):
    out, result = run
    stages = [line.split("\t")[0] for line in (out / "timings.tsv").read_text().splitlines()]
    rounds = ["dagger", "final", "dagger2", "final2"]
    assert stages == ["data", "vision", "base", *rounds, "export"]
    assert json.loads((out / "recipe.json").read_text())["name"] == "debug"
    for round_ in rounds[::2]:
        assert json.loads((out / round_ / "index_dt.json").read_text())["dagger"]["policy"].startswith("server")
    model = out / "export" / "uss-tiny.onnx"
    assert f"the model to serve is {model}" in result.stderr
    engine = Engine(model)  # the server's own loader: the contract holds and the weights are the trained ones
    provenance = engine.provenance
    assert provenance["trained"] is True and provenance["identity"]["recipe"] == "debug"
    assert provenance["identity"]["stage"] == "final2" and provenance["init"] == "uss.pt"
    assert provenance["init_meta"]["identity"]["stage"] == "final"  # each round's stage starts from the one before


def test_a_rerun_skips_the_stages_done_and_another_recipe_is_refused(run, uss_train_main):
    out, _ = run
    again = uss_train_main("--recipe", "debug", "--out", str(out), "--no-progress")  # finds every stage on disk
    assert again.returncode == 0, again.stderr[-2000:]
    assert again.stderr.count("done before, skipped") == len(STAGES)
    other = uss_train_main("--recipe", "debug", "--out", str(out), "--set", "base.steps=4", "--no-progress")
    assert other.returncode == 2 and "holds a run of another recipe" in other.stderr


def test_recipes_are_listed_shown_and_checked(uss_train_main):
    listed = uss_train_main("--list")
    assert listed.returncode == 0 and "tiny" in listed.stdout and "debug" in listed.stdout
    shown = uss_train_main("--show", "--set", "base.steps=1000", "--set", "objective.lambda_wm=0.2")
    recipe = json.loads(shown.stdout)
    assert recipe["name"] == "tiny" and recipe["base"]["steps"] == 1000 and recipe["objective"]["lambda_wm"] == 0.2
    for args, message in (
        (["--set", "base.stepz=5"], "Stage has no field 'stepz'; did you mean steps?"),
        (["--set", "base.steps=many"], "--set base.steps: expected int, got 'many'"),
        (["--set", "base=5"], "'base' is a group of fields"),
        (["--set", "base.steps"], "expected FIELD=VALUE"),
        (["--recipe", "tinyy"], "unknown recipe 'tinyy' (known: tiny, debug); did you mean tiny?"),
        (["--set", "base.warmup=5000"], "base.warmup must be in 0..steps-1"),
        (["--set", "base.context_frames=9"], "base.context_frames must be in 0..4 (the memory)"),
        ([], "--out: the run folder is required"),
    ):
        result = uss_train_main(*args)
        assert result.returncode == 2 and message in result.stderr, (args, result.stderr)
