"""`uss-bench` against a real `uss-serve`: a short run gives every prompt type's figures over both transports,
with the in-process baseline (the server package's, in a process of its own), and writes its JSON, Markdown and
PNG; without a model file or without the server package the baseline is reported as not run instead of failing
the benchmark. (Figures are checked for form, never for speed.)"""

import json

import pytest
from server_harness import model_file
from uss_client import protocol as P
from uss_client.bench import Progress, main
from uss_client.bench_baseline import BaselineUnavailable, InProcessBaseline


def test_short_run_gives_all_prompt_types_over_both_transports(server, tmp_path, capsys):
    out = tmp_path / "bench"
    flags = "--prompt all --transport both --streams 2 --seconds 0.5 --warmup 0.2 --size 160x120 --jpeg --threads 1"
    argv = ["--server", server.http, *flags.split(), "--model", str(model_file()), "--out", str(out), "--quiet"]
    assert main(argv) == 0
    printed = capsys.readouterr()
    report = json.loads((out / "bench.json").read_text())
    assert report["model"]["file"] == model_file().name and report["machine"]["cores"] >= 1
    assert "uss-bench: machine" in printed.err and report["model"]["config"] in printed.err

    runs = {(r["transport"], r["prompt"]): r for r in report["runs"]}
    assert set(runs) == {(t, k) for t in ("http", "ws") for k in P.PROMPT_TYPES}
    for run in runs.values():
        assert run["streams"] == 2 and run["steps"] > 0 and run["errors"] == [], {**run, "latencies_ms": "..."}
        assert run["seconds"] >= 0.5 and run["fps"] == pytest.approx(run["steps"] / run["seconds"], rel=1e-2)
        assert run["steps"] >= 2 * 5  # --min-steps 5 (the default) for each of the 2 streams
        assert run["fps_per_stream"] == pytest.approx(run["fps"] / 2, rel=1e-3)
        lat = run["latency_ms"]
        assert 0 < lat["p50"] <= lat["p90"] <= lat["p99"] and len(run["latencies_ms"]) == run["steps"]
        assert set(run["server_timing_mean_ms"]) == set(P.TIMING_FIELDS)
        assert run["server_timing_mean_ms"]["inference_ms"] > 0
        assert run["dropped"] == 0  # one step in flight per session: nothing for the server to drop

    base = report["baseline"]
    assert base["available"] and base["mode"] == "pipeline" and base["threads"] == 1
    assert [b["prompt"] for b in base["runs"]] == list(P.PROMPT_TYPES) and all(b["fps"] > 0 for b in base["runs"])
    assert set(report["ratios"]) == {f"{t}/{k}" for t, k in runs}
    for key, ratio in report["ratios"].items():
        transport, kind = key.split("/")
        want = runs[transport, kind]["fps"] / next(b["fps"] for b in base["runs"] if b["prompt"] == kind)
        assert ratio == pytest.approx(want, rel=1e-3)
    goals = {g["goal"] for g in report["goals"]}
    assert any("text within 5%" in g for g in goals) and any("in-process baseline" in g for g in goals)

    markdown = (out / "bench.md").read_text()
    for kind in P.PROMPT_TYPES:
        assert f"| {kind} | ws |" in markdown and f"| {kind} | http |" in markdown
    assert markdown in printed.out
    assert (out / "bench.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_baseline_that_cannot_run_is_reported_not_fatal(server, tmp_path, capsys):
    out = tmp_path / "bench"
    flags = "--prompt box --transport ws --seconds 0.3 --warmup 0 --size 64x48 --quiet"
    argv = ["--server", server.http, *flags.split(), "--model", str(tmp_path / "missing.onnx"), "--out", str(out)]
    assert main(argv) == 0
    report = json.loads((out / "bench.json").read_text())
    assert report["runs"][0]["steps"] > 0 and report["ratios"] == {}
    assert not report["baseline"]["available"] and "--model: no file at" in report["baseline"]["reason"]
    assert "In-process baseline not run: --model: no file at" in (out / "bench.md").read_text()


def test_bad_arguments_are_refused_by_name(server, tmp_path, capsys):
    assert main(["--server", server.http, "--size", "640by480", "--out", str(tmp_path)]) == 2
    assert "--size must be WxH in pixels, e.g. 640x480, got '640by480'" in capsys.readouterr().err
    assert main(["--server", server.http, "--views", "7", "--out", str(tmp_path)]) == 2
    assert "--views 7: the server's model takes" in capsys.readouterr().err


def test_baseline_checks_it_runs_the_servers_model(server):
    """The server sends clients its provenance with paths cut to file names; the baseline still recognises
    its own model file, and refuses another one."""
    import httpx

    from uss_serve.inprocess_bench import Baseline, BaselineUnavailable

    served = httpx.get(server.http + P.HTTP_MODEL, timeout=30).json()["model"]
    Baseline(model_file(), threads=1, server_model=served)
    other = {**served, "provenance": {**served["provenance"], "seed": -1}}
    with pytest.raises(BaselineUnavailable, match="not the model the server runs"):
        Baseline(model_file(), threads=1, server_model=other)


def test_baseline_process_refuses_another_model_and_uss_bench_says_why(server, tmp_path):
    """The same check across the process boundary: the reason reaches the report."""
    import httpx

    metadata = httpx.get(server.http + P.HTTP_MODEL, timeout=30).json()
    served = metadata["model"]
    other = {**served, "provenance": {**served["provenance"], "seed": -1}}
    with pytest.raises(BaselineUnavailable, match="not the model the server runs"):
        InProcessBaseline(other, metadata["views"], (64, 48), None, model_file(), threads=1)


def test_without_the_server_package_the_baseline_is_reported_not_run(server, tmp_path, monkeypatch):
    """uss-bench looks for uss_serve with find_spec (never imports it); where it is absent, the report says so."""
    import importlib.util

    find_spec = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "uss_serve" else find_spec(name, *a)
    )
    out = tmp_path / "bench"
    flags = "--prompt point --transport ws --seconds 0.3 --warmup 0 --size 64x48 --quiet"
    assert main(["--server", server.http, *flags.split(), "--model", str(model_file()), "--out", str(out)]) == 0
    report = json.loads((out / "bench.json").read_text())
    assert report["runs"][0]["steps"] > 0 and report["ratios"] == {}
    assert not report["baseline"]["available"]
    assert "the server package uss_serve is not installed in this environment" in report["baseline"]["reason"]


def test_progress_into_a_log_is_one_line_per_phase(capsys):
    progress = Progress(0.02, quiet=False)  # stderr is pytest's capture here, not a terminal: no bar redrawn
    with progress.phase("ws box", 0.01):
        pass
    progress.close()
    assert capsys.readouterr().err == "uss-bench: ws box (0.01 s)\n"
