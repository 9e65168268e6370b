"""`uss-bench --rate` / `--find-capacity` against a real `uss-serve`: robots open-loop at the control rate give a
report whose counts add up (every frame due is sent or dropped, every frame sent ends in one outcome), a rate no
higher than asked, staggered phases, and fleet.json/.md/.png; the capacity search's progress lines and verdict
agree with its trials; its bisection, on a scripted trial, finds the edge; bad flags are refused by name.
(Figures are checked for form and consistency, never for speed.)"""

import json

import pytest
from uss_client.bench import main
from uss_client.bench_capacity import AT_LIMIT, BRACKETED, OUT_OF_TIME, find_capacity
from uss_client.bench_fleet_report import HOLD_RATE_FRACTION
from uss_client.watchdog import DEFAULT_DEADLINE_S

FAST = "--seconds 1 --warmup 0.3 --size 160x120 --jpeg --quiet"


def run_bench(server, tmp_path, flags: str) -> tuple[dict, str]:
    out = tmp_path / "fleet"
    assert main(["--server", server.http, *flags.split(), "--out", str(out)]) == 0
    return json.loads((out / "fleet.json").read_text()), (out / "fleet.md").read_text()


def check_trial(trial: dict, rate: float) -> None:
    """The counts of one trial add up, per robot and in total, whatever the machine's speed."""
    robots = trial["per_robot"]
    assert len(robots) == trial["robots"]
    for r in robots:
        assert r["errors"] == [], r
        assert r["due"] == r["sent"] + r["drops"]
        assert r["sent"] == r["results"] + r["server_dropped"] + r["timeouts"] + r["failed"]
        assert 0 <= r["deadline_misses"] <= r["results"] + r["timeouts"]
        assert r["achieved_hz"] == pytest.approx(r["results"] / trial["seconds"], abs=1e-3)
        # A robot's schedule gives at most one frame per period in the window, plus one at its edge.
        assert r["due"] <= trial["seconds"] * rate + 1
        assert r["achieved_hz"] <= rate + 1 / trial["seconds"] + 1e-6
        if r["results"]:
            assert 0 < r["rtt_ms"]["p50"] <= r["rtt_ms"]["p99"] <= r["age_ms_p99"] + 1e-3
    for key in ("due", "sent", "drops", "results", "server_dropped", "timeouts", "failed", "deadline_misses"):
        assert trial[key] == sum(r[key] for r in robots), key
    achieved = [r["achieved_hz"] for r in robots]
    assert trial["achieved_hz"]["min"] == min(achieved) and trial["achieved_hz"]["max"] == max(achieved)
    assert trial["holds"] == (trial["why_not"] == [])
    assert trial["holds"] <= (trial["deadline_misses"] == 0 and min(achieved) >= HOLD_RATE_FRACTION * rate)


def test_a_fleet_at_the_control_rate_reports_each_robot(server, tmp_path, capsys):
    report, markdown = run_bench(server, tmp_path, f"--rate 20 --streams 3 --prompt point {FAST}")
    printed = capsys.readouterr()
    assert report["mode"] == "fleet" and report["capacity"] is None and len(report["trials"]) == 1
    s = report["settings"]
    assert s["rate_hz"] == 20 and s["prompt"] == "point" and s["deadline_s"] == DEFAULT_DEADLINE_S
    assert s["max_p99_ms"] == DEFAULT_DEADLINE_S * 1000
    trial = report["trials"][0]
    check_trial(trial, 20)
    assert trial["results"] > 0
    # Staggered: robot i starts i/K of a period (50 ms) after robot 0.
    assert [r["phase_s"] for r in trial["per_robot"]] == pytest.approx([0.0, 0.05 / 3, 0.1 / 3], abs=1e-4)
    assert "uss-bench: 3 robot(s) at 20 Hz: achieved" in printed.err
    assert "| 3 | " in markdown and "| robot | phase s |" in markdown and markdown in printed.out
    assert (tmp_path / "fleet" / "fleet.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_schedule_faster_than_the_server_drops_frames(server, tmp_path):
    """At 1 kHz a frame falls due every millisecond, far faster than a step of any model through the server:
    frames that fall due while a reply is outstanding are replaced, counted as drops, and the fleet is not held."""
    report, _ = run_bench(server, tmp_path, f"--rate 1000 --streams 1 {FAST}")
    trial = report["trials"][0]
    check_trial(trial, 1000)
    assert trial["drops"] > 0 and trial["results"] > 0
    assert not trial["holds"] and any("% of 1000 Hz" in why for why in trial["why_not"])


def test_find_capacity_reports_every_trial_and_a_verdict_they_support(server, tmp_path, capsys):
    report, markdown = run_bench(
        server, tmp_path, f"--find-capacity --rate 5 --streams 2 --capacity-budget 60 --max-p99-ms 1000 {FAST}"
    )
    printed = capsys.readouterr().err
    cap, trials = report["capacity"], report["trials"]
    assert cap["limit"] == 2 and cap["limit_from"] == "--streams" and cap["stopped"] in (AT_LIMIT, BRACKETED)
    assert printed.count(" robot(s) at 5 Hz: achieved ") == len(trials)
    for trial in trials:
        check_trial(trial, 5)
    held = [t["robots"] for t in trials if t["holds"]]
    assert cap["robots"] == max(held, default=0)
    assert [t["robots"] for t in trials][:1] == [1]
    assert cap["estimate"]["fps"] > 0 and cap["estimate"]["robots"] == pytest.approx(cap["estimate"]["fps"] / 5, 1e-3)
    assert f"**Capacity: {cap['robots']} robot(s) at 5 Hz**" in markdown
    assert report["goals"] == []  # the capacity goal is set at 10 Hz


def scripted(holds_up_to: int, log: list[int]):
    def trial(k: int) -> dict:
        log.append(k)
        return {"robots": k, "holds": k <= holds_up_to}

    return trial


@pytest.mark.parametrize(
    ("holds_up_to", "limit", "tried", "capacity", "stopped"),
    [
        (5, 16, [1, 2, 4, 8, 6, 5], 5, BRACKETED),
        (4, 16, [1, 2, 4, 8, 6, 5], 4, BRACKETED),
        (0, 16, [1], 0, BRACKETED),
        (100, 12, [1, 2, 4, 8, 12], 12, AT_LIMIT),
        (2, 3, [1, 2, 3], 2, BRACKETED),
    ],
)
def test_the_search_doubles_then_bisects(holds_up_to, limit, tried, capacity, stopped):
    log: list[int] = []
    search = find_capacity(scripted(holds_up_to, log), limit, budget_s=1e9, trial_s=1.0)
    assert log == tried and search.capacity == capacity and search.stopped == stopped
    assert [t["robots"] for t in search.trials] == tried


def test_the_search_stops_before_a_trial_would_overrun_its_budget():
    now = [0.0]

    def trial(k: int) -> dict:
        now[0] += 10.0  # each trial takes 10 s on this clock
        return {"robots": k, "holds": True}

    search = find_capacity(trial, 64, budget_s=35.0, trial_s=10.0, clock=lambda: now[0])
    assert [t["robots"] for t in search.trials] == [1, 2, 4]  # a fourth would end at 40 s
    assert search.capacity == 4 and search.stopped == OUT_OF_TIME and search.first_failing is None


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        ("--rate 0", "--rate must be > 0 Hz"),
        ("--rate -5", "--rate must be > 0 Hz"),
        ("--find-capacity --transport http", "drive robots over WebSocket only"),
        ("--rate 10 --transport both", "give --transport ws or leave it out"),
        ("--rate 10 --prompt all", "--rate runs one prompt type per fleet"),
        ("--rate 10 --rounds 2", "--rounds applies to the FPS benchmark"),
        ("--rate 10 --deadline 0", "--deadline must be > 0 seconds"),
        ("--find-capacity --capacity-budget 0", "--capacity-budget must be > 0 seconds"),
        ("--rate 10 --streams 0", "--streams must be >= 1"),
        ("--rate 10 --streams 100000", "the server holds at most"),
    ],
)
def test_bad_fleet_flags_are_refused_by_name(server, tmp_path, capsys, flags, message):
    assert main(["--server", server.http, *flags.split(), "--out", str(tmp_path)]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "fleet.json").exists()
