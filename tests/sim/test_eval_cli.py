"""`uss-eval` end to end: baselines without a server, and a short closed loop through a real uss-serve
process on a free loopback port over the real protocol; and the degraded-teacher diagnostic
(`uss-sim-diagnose degraded-teacher`), which runs through the same evaluation loop."""

import json
import re

import httpx
import pytest
from uss_sim.diagnostics.cli import main as diagnose
from uss_sim.eval_cli import main


def test_still_baseline_writes_table_and_video(tmp_path, capsys):
    table, video = tmp_path / "still", tmp_path / "still.gif"
    rc = main(
        [
            "--policy",
            "still",
            "--split",
            "stt",
            "--prompt",
            "box",
            "--episodes",
            "2",
            "--seed",
            "3",
            "--max-steps",
            "12",
            "--table",
            str(table),
            "--video",
            str(video),
            "--no-progress",
        ]
    )
    assert rc == 0
    out = capsys.readouterr().out
    assert "SR " in out and "| stt | box | still | 2 |" in out
    report = json.loads(table.with_suffix(".json").read_text())
    assert [e["seed"] for e in report["episodes"]] == [3, 4]
    assert all(e["steps"] <= 12 for e in report["episodes"])
    assert video.stat().st_size > 1000


def test_csrt_baseline_runs_on_a_box(tmp_path):
    rc = main(
        [
            "--policy",
            "csrt",
            "--split",
            "dt",
            "--prompt",
            "box",
            "--episodes",
            "1",
            "--max-steps",
            "10",
            "--table",
            str(tmp_path / "csrt"),
            "--no-progress",
        ]
    )
    assert rc == 0
    assert json.loads((tmp_path / "csrt.json").read_text())["episodes"][0]["steps"] <= 10


def test_compare_teacher_measures_commands_against_the_teachers(tmp_path, capsys):
    """The teacher agrees with itself exactly; standing still differs by the teacher's own mean speed."""
    for policy in ("teacher", "still"):
        rc = main(
            [
                "--policy",
                policy,
                "--split",
                "stt",
                "--prompt",
                "text",
                "--episodes",
                "1",
                "--max-steps",
                "15",
                "--table",
                str(tmp_path / policy),
                "--compare-teacher",
                "--no-progress",
            ]
        )
        assert rc == 0
    assert "Commands against the teacher's" in capsys.readouterr().out
    same = json.loads((tmp_path / "teacher.json").read_text())["teacher_agreement"]
    still = json.loads((tmp_path / "still.json").read_text())["teacher_agreement"]
    for axis in ("vx", "vy", "yaw_rate"):
        assert same[axis]["mean_abs_diff"] == pytest.approx(0.0, abs=1e-9)
        assert same[axis]["policy_mean"] == pytest.approx(same[axis]["teacher_mean"])
        assert still[axis]["policy_mean"] == 0.0 and still[axis]["corr"] is None  # a constant has no correlation
        assert still[axis]["mean_abs_diff"] == pytest.approx(still[axis]["teacher_mean_abs"])
    assert still["vx"]["mean_abs_diff"] > 0.05  # the teacher walks off after the target; standing still does not
    assert "teacher_agreement" not in json.loads((tmp_path / "teacher.json").read_text())["episodes"][0]


def test_bad_arguments_are_refused(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--split", "stt"])
    assert exc.value.code == 2 and "--server" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--policy", "csrt", "--prompt", "text"])
    with pytest.raises(SystemExit):
        main(["--policy", "still", "--video", "out.avi"])
    capsys.readouterr()
    with pytest.raises(SystemExit):
        main(["--policy", "still", "--jpeg", "85"])
    assert "--jpeg is how frames go to a server: it needs --server" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--server", "ws://127.0.0.1:9", "--jpeg", "0"])
    assert "--jpeg QUALITY must be in 1..100, got 0" in capsys.readouterr().err
    # The degraded teacher is a diagnostic of its own: uss-eval's teacher is the plain privileged one.
    moved = (("--teacher-sees", "front"), ("--teacher-unseen", "search"), ("--teacher-aim-scale", "0.5"))
    for flag, value in (*moved, ("--teacher-aim-noise", "0.2")):
        with pytest.raises(SystemExit):
            main(["--policy", "teacher", flag, value])
        assert f"unrecognized arguments: {flag} {value}" in capsys.readouterr().err


def test_the_degraded_teacher_refuses_what_it_cannot_run(capsys):
    with pytest.raises(SystemExit) as exc:
        diagnose(["degraded-teacher", "--unseen", "search"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "--unseen needs --sees cameras or front" in err
    assert "usage: uss-sim-diagnose degraded-teacher" in err
    with pytest.raises(SystemExit):
        diagnose(["degraded-teacher", "--aim-scale", "-1"])
    assert "teacher aim scale: expected a finite number >= 0, got -1.0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        diagnose(["degraded-teacher", "--episodes", "0"])
    assert "--episodes must be >= 1, got 0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        diagnose([])  # which diagnostic is required
    assert "degraded-teacher" in capsys.readouterr().err


def test_the_degraded_teacher_help_says_what_it_measures(capsys):
    with pytest.raises(SystemExit) as exc:
        diagnose(["degraded-teacher", "--help"])
    out = capsys.readouterr().out
    assert exc.value.code == 0
    for words in ("What perception costs", "not a policy to compare models with", "--sees", "--aim-noise"):
        assert words in out


def test_a_degraded_teacher_is_labelled_as_such_in_its_report(tmp_path):
    rc = diagnose(
        [
            "degraded-teacher",
            "--sees",
            "cameras",
            "--aim-scale",
            "0.33",
            "--split",
            "dt",
            "--episodes",
            "1",
            "--max-steps",
            "10",
            "--table",
            str(tmp_path / "t_0.33"),
            "--no-progress",
        ]
    )
    assert rc == 0
    report = tmp_path / "t_0.33.json"  # the dot in the name stays: no suffix is cut off
    assert json.loads(report.read_text())["policy"] == "teacher (sees cameras, aim x0.33)"
    assert (tmp_path / "t_0.33.md").is_file()


def test_closed_loop_through_a_real_server(server, tmp_path, capsys):
    rc = main(
        [
            "--server",
            f"ws://{server.host}:{server.port}",
            "--split",
            "dt",
            "--prompt",
            "point",
            "--episodes",
            "1",
            "--max-steps",
            "6",
            "--table",
            str(tmp_path / "srv"),
            "--video",
            str(tmp_path / "srv.mp4"),
            "--no-progress",
        ]
    )
    assert rc == 0, capsys.readouterr().err
    report = json.loads((tmp_path / "srv.json").read_text())
    assert report["policy"] == "server" and report["episodes"][0]["steps"] >= 1
    assert (tmp_path / "srv.mp4").stat().st_size > 1000


def _decode_seconds(server) -> float:
    """The server's summed JPEG decode time (its Prometheus metrics); raw frames add nothing to it."""
    metrics = httpx.get(f"{server.http}/metrics").text
    return float(re.search(r'uss_step_phase_seconds_sum\{phase="decode"\} (\S+)', metrics).group(1))


def test_frames_go_as_jpeg_of_camera_size_as_a_robot_sends_them(server, tmp_path, capsys):
    before = _decode_seconds(server)
    flags = "--split stt --prompt box --episodes 1 --max-steps 4 --image-size 256 --jpeg 85 --no-progress"
    rc = main(["--server", server.ws, *flags.split(), "--table", str(tmp_path / "jpeg")])
    assert rc == 0, capsys.readouterr().err
    report = json.loads((tmp_path / "jpeg.json").read_text())
    assert report["policy"] == "server (JPEG q85)" and report["episodes"][0]["steps"] >= 1
    assert _decode_seconds(server) > before  # the server decoded them
