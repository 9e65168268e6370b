"""uss-eval-summary: reports written by uss-eval's own writer, pooled per label, split and prompt."""

from __future__ import annotations

import json

import pytest
from uss_sim.evaluate import EvalReport
from uss_sim.metrics import EpisodeResult, aggregate, wilson_interval
from uss_sim.summary import main, pool


def _report(path, policy, split, prompt, episodes):
    results = [
        EpisodeResult(outcome, outcome == "success", outcome == "collision", steps, following, seed, split)
        for seed, outcome, steps, following in episodes
    ]
    EvalReport(results, aggregate(results), policy, split, prompt, 3).write(path)
    return path.with_suffix(".json")


@pytest.fixture()
def reports(tmp_path):
    a = _report(
        tmp_path / "m_dt_box_0",
        "server",
        "dt",
        "box",
        [(0, "success", 100, 90), (1, "lost", 50, 10), (2, "collision", 50, 40)],
    )
    b = _report(tmp_path / "m_dt_box_10", "server", "dt", "box", [(10, "success", 200, 200), (11, "lost", 100, 0)])
    c = _report(tmp_path / "csrt_dt", "csrt", "dt", "box", [(0, "lost", 100, 30)])
    return a, b, c


def test_blocks_of_seeds_pool_into_one_cell(reports, tmp_path, capsys):
    a, b, c = reports
    cells = pool([f"default={tmp_path}/m_dt_box_*.json", str(c)])
    assert [(x.label, x.split, x.prompt) for x in cells] == [("default", "dt", "box"), ("csrt", "dt", "box")]
    m = cells[0].metrics
    assert m.episodes == 5 and m.sr == pytest.approx(40.0) and m.cr == pytest.approx(20.0)
    assert m.tr == pytest.approx(100 * (90 + 10 + 40 + 200 + 0) / 500)  # step-weighted over the pooled episodes
    assert m.sr_ci95 == pytest.approx(wilson_interval(2, 5)) and cells[0].seeds == (0, 11) and cells[0].files == 2

    out, png = tmp_path / "summary", tmp_path / "summary.png"
    assert main([f"default={a}", f"default={b}", str(c), "--out", str(out), "--plot", str(png)]) == 0
    printed = capsys.readouterr().out
    assert "| default | dt | box | 5 | 0-11 | 40.0 | 12-77 |" in printed
    rows = json.loads(out.with_suffix(".json").read_text())
    assert rows[0]["SR"] == 0.4 and rows[0]["SR_ci95"] == [0.118, 0.769] and rows[1]["label"] == "csrt"
    assert png.stat().st_size > 5000 and png.read_bytes()[:4] == b"\x89PNG"


def test_the_same_episode_twice_and_bad_files_are_refused(reports, tmp_path, capsys):
    a, _, _ = reports
    assert main([f"x={a}", f"x={a}"]) == 2
    assert "episode seed 0 of x/dt/box is already pooled" in capsys.readouterr().err
    assert main([f"y={a}", f"z={a}"]) == 0  # other labels are other cells
    capsys.readouterr()
    assert main([str(tmp_path / "none_*.json")]) == 2
    assert "no report matches" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text('{"policy": "server"}')
    assert main([str(bad)]) == 2
    assert "not a uss-eval JSON report (lacks split, prompt, episodes)" in capsys.readouterr().err
    bad.write_text(
        json.dumps(
            {
                "policy": "still",
                "split": "dt",
                "prompt": "box",
                "episodes": [
                    {"outcome": "lost", "success": False, "collided": False, "steps": 5, "following_steps": 0}
                ],
            }
        )
    )
    assert main([str(bad)]) == 2
    assert "an episode without its seed" in capsys.readouterr().err
    bad.write_text(json.dumps({"policy": "still", "split": "dt", "prompt": "box", "episodes": [{"outcome": "lost"}]}))
    assert main([str(bad)]) == 2
    assert "an episode is not a uss-eval episode record" in capsys.readouterr().err
    bad.write_text("not json")
    assert main([str(bad)]) == 2
    assert "not a uss-eval JSON report" in capsys.readouterr().err
