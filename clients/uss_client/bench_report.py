"""`uss-bench` results: figures per run, the throughput goals they are held to, and the JSON / Markdown / PNG
outputs."""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path
from typing import Any

import numpy as np

from uss_client import protocol as P
from uss_client.bench_load import StreamStats

SPATIAL = ("point", "box", "mask")
# The throughput the server is built for: the embedded default model on two CPU cores with 3 views.
GOAL_WS_FPS = 10.0  # steps/s per prompt type, per stream, over WebSocket
GOAL_TEXT_GAP = 0.05  # text FPS within 5 % of the spatial prompts' mean
GOAL_BASELINE_RATIO = 0.9  # WebSocket throughput over the in-process baseline


def percentiles(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "p90": None, "p99": None, "mean": None}
    arr = np.asarray(values, np.float64)
    out = {f"p{q}": round(float(np.percentile(arr, q)), 3) for q in (50, 90, 99)}
    out["mean"] = round(float(arr.mean()), 3)
    return out


def summarise_run(
    transport: str, prompt: str, streams: list[StreamStats], seconds: float, concurrent: int
) -> dict[str, Any]:
    """Pool the streams of every round: `seconds` is the windows' total length, `concurrent` = K."""
    latencies = [x for s in streams for x in s.latencies_ms]
    timings = [t for s in streams for t in s.timings]
    steps = sum(s.steps for s in streams)
    phases = {}
    for name in P.TIMING_FIELDS:
        values = [t[name] for t in timings if name in t]
        phases[name] = round(float(np.mean(values)), 3) if values else None
    fps = steps / seconds if seconds > 0 else 0.0
    return {
        "transport": transport,
        "prompt": prompt,
        "streams": concurrent,
        "seconds": round(seconds, 3),
        "steps": steps,
        "fps": round(fps, 3),  # all streams together
        "fps_per_stream": round(fps / concurrent, 3),
        "latency_ms": percentiles(latencies),
        "server_timing_mean_ms": phases,
        "dropped": sum(s.dropped for s in streams),
        "server_dropped": sum(s.server_dropped for s in streams),
        "errors": [e for s in streams for e in s.errors][:10],
        "latencies_ms": [round(x, 3) for x in latencies],  # for the plot; left out of the Markdown
    }


def summarise_baseline(prompt: str, results: list[dict[str, Any]]) -> dict[str, Any]:
    """Pool the rounds of one prompt type: steps over the windows' total length."""
    steps = sum(r["steps"] for r in results)
    seconds = sum(r["seconds"] for r in results)
    return {
        "prompt": prompt,
        "steps": steps,
        "seconds": round(seconds, 3),
        "fps": round(steps / seconds, 3) if seconds > 0 else 0.0,
        "latency_ms": percentiles([x for r in results for x in r["latencies_ms"]]),
    }


def machine() -> dict[str, Any]:
    info: dict[str, Any] = {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
    }
    try:
        info["cores_usable"] = len(os.sched_getaffinity(0))
    except AttributeError:
        pass
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                info["cpu"] = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        info["load_average"] = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        pass
    for module in ("numpy", "onnxruntime", "websockets", "msgpack"):
        try:
            info[module] = __import__(module).__version__
        except Exception:  # noqa: BLE001 - absent or versionless: just not reported
            pass
    return info


def goals(runs: list[dict[str, Any]], baseline: dict[str, Any]) -> list[dict[str, Any]]:
    out = []
    ws = {r["prompt"]: r for r in runs if r["transport"] == "ws"}
    for prompt, run in ws.items():
        out.append(
            {
                "goal": f"WS {prompt}: >= {GOAL_WS_FPS:g} FPS per stream",
                "value": run["fps_per_stream"],
                "met": run["fps_per_stream"] >= GOAL_WS_FPS,
            }
        )
    for transport in ("ws", "http"):
        by = {r["prompt"]: r["fps"] for r in runs if r["transport"] == transport}
        spatial = [by[k] for k in SPATIAL if k in by]
        if "text" in by and spatial:
            ref = float(np.mean(spatial))
            gap = (by["text"] - ref) / ref if ref > 0 else float("inf")
            out.append(
                {
                    "goal": f"{transport.upper()} text within {GOAL_TEXT_GAP:.0%} of the spatial prompts' mean",
                    "value": round(gap, 4),
                    "met": abs(gap) <= GOAL_TEXT_GAP,
                }
            )
    if baseline.get("available"):
        base = {b["prompt"]: b["fps"] for b in baseline["runs"]}
        for prompt, run in ws.items():
            if base.get(prompt):
                ratio = run["fps"] / base[prompt]
                out.append(
                    {
                        "goal": f"WS {prompt}: >= {GOAL_BASELINE_RATIO:g}x the in-process baseline",
                        "value": round(ratio, 4),
                        "met": ratio >= GOAL_BASELINE_RATIO,
                    }
                )
    return out


def ratios(runs: list[dict[str, Any]], baseline: dict[str, Any]) -> dict[str, float]:
    if not baseline.get("available"):
        return {}
    base = {b["prompt"]: b["fps"] for b in baseline["runs"]}
    return {
        f"{r['transport']}/{r['prompt']}": round(r["fps"] / base[r["prompt"]], 4) for r in runs if base.get(r["prompt"])
    }


# --- outputs ------------------------------------------------------------------------------------------------------


def fmt(value: Any, digits: int = 1) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def header_lines(report: dict[str, Any], title: str) -> list[str]:
    """A report's title, and the command, machine and model it measured (the first lines of its Markdown)."""
    m, model = report["machine"], report["model"]
    return [
        f"# {title}",
        "",
        f"- command: `{' '.join(report['command'])}`",
        f"- machine: {m.get('cpu')}, {m.get('cores_usable', m.get('cores'))} usable cores, {m.get('platform')}, "
        f"load average {m.get('load_average')} at the start",
        f"- model: {model.get('file')} (config {model.get('config')}, "
        f"{'UNTRAINED seeded weights' if model.get('untrained') else 'trained weights'}), "
        f"{report['views']} views at {model.get('input_size')} px, server {report['server']}",
    ]


def frames_text(settings: dict[str, Any]) -> str:
    """How a report's frames went out: "640x480 as JPEG q90" or "... as raw uint8 RGB"."""
    sent = f"JPEG q{settings['jpeg_quality']}" if settings["jpeg"] else "raw uint8 RGB"
    return f"{settings['size']} as {sent}"


def markdown(report: dict[str, Any]) -> str:
    s = report["settings"]
    lines = [
        *header_lines(report, "uss-bench"),
        f"- load: {s['streams']} stream(s), {s['rounds']} x at least {s['seconds']:g} s and {s['min_steps']} replies "
        f"per stream measured, each after {s['warmup']:g} s warm-up, frames {frames_text(s)}",
        "",
        "| prompt | transport | FPS (all streams) | FPS per stream | p50 ms | p90 ms | p99 ms | server total ms "
        "| inference | decode | preprocess | queue | dropped | vs baseline |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in report["runs"]:
        t, lat = r["server_timing_mean_ms"], r["latency_ms"]
        ratio = report["ratios"].get(f"{r['transport']}/{r['prompt']}")
        lines.append(
            f"| {r['prompt']} | {r['transport']} | {fmt(r['fps'])} | {fmt(r['fps_per_stream'])} | {fmt(lat['p50'])} "
            f"| {fmt(lat['p90'])} | {fmt(lat['p99'])} | {fmt(t['total_ms'])} | {fmt(t['inference_ms'])} "
            f"| {fmt(t['decode_ms'])} | {fmt(t['preprocess_ms'])} | {fmt(t['queue_ms'])} | {r['dropped']} "
            f"| {'-' if ratio is None else f'{ratio:.2f}x'} |"
        )
    b = report["baseline"]
    lines.append("")
    if b.get("available"):
        lines += [
            f"In-process baseline ({b['mode']}: {b['mode_means']}; {b['threads']} ONNX Runtime threads, "
            f"`{b['model']}`):",
            "",
            "| prompt | FPS | p50 ms | p90 ms | p99 ms |",
            "|---|---|---|---|---|",
        ]
        for r in b["runs"]:
            lat = r["latency_ms"]
            lines.append(
                f"| {r['prompt']} | {fmt(r['fps'])} | {fmt(lat['p50'])} | {fmt(lat['p90'])} | {fmt(lat['p99'])} |"
            )
    else:
        lines.append(f"In-process baseline not run: {b.get('reason')}")
    lines += ["", "Goals (set for the embedded default model on two CPU cores with 3 views):", ""]
    for g in report["goals"]:
        lines.append(f"- [{'x' if g['met'] else ' '}] {g['goal']}: {g['value']}")
    errors = [(r["transport"], r["prompt"], e) for r in report["runs"] for e in r["errors"]]
    if errors:
        lines += ["", "Errors:", ""] + [f"- {t}/{p}: {e}" for t, p, e in errors]
    return "\n".join(lines) + "\n"


def plot(report: dict[str, Any], path: Path) -> str | None:
    """FPS per prompt type and transport (with the baseline), and the latency distributions. Returns why no
    plot was written, or None."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return "matplotlib is not installed (pip install 'uss-client[bench]')"
    runs = report["runs"]
    prompts = list(dict.fromkeys(r["prompt"] for r in runs))
    transports = list(dict.fromkeys(r["transport"] for r in runs))
    base = {b["prompt"]: b["fps"] for b in report["baseline"].get("runs", [])}
    series = transports + (["in-process"] if base else [])
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.5))
    width = 0.8 / max(len(series), 1)
    x = np.arange(len(prompts))
    for i, name in enumerate(series):
        if name == "in-process":
            values = [base.get(p, 0.0) for p in prompts]
        else:
            by = {r["prompt"]: r["fps"] for r in runs if r["transport"] == name}
            values = [by.get(p, 0.0) for p in prompts]
        ax1.bar(x + (i - (len(series) - 1) / 2) * width, values, width, label=name)
    ax1.axhline(GOAL_WS_FPS, color="grey", linestyle="--", linewidth=1, label=f"{GOAL_WS_FPS:g} FPS goal")
    ax1.set_xticks(x, prompts)
    ax1.set_ylabel(f"steps per second ({report['settings']['streams']} stream(s) together)")
    ax1.set_title("Throughput per prompt type")
    ax1.legend(loc="lower right", fontsize=8)
    data = [r["latencies_ms"] or [np.nan] for r in runs]
    ax2.boxplot(data, showfliers=False)
    ax2.set_xticks(np.arange(1, len(runs) + 1), [f"{r['prompt']}\n{r['transport']}" for r in runs], fontsize=8)
    ax2.set_ylabel("round trip, client clock (ms)")
    ax2.set_title("Latency (box: p25-p75, whiskers: 1.5 IQR)")
    fig.suptitle(
        f"uss-bench: {report['model'].get('file')} ({report['model'].get('config')}), {report['views']} "
        f"views, {report['machine'].get('cpu')}",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return None


def write_outputs(
    report: dict[str, Any], out: Path, stem: str = "bench", render_markdown=None, render_plot=None
) -> dict[str, str]:
    """STEM.json, STEM.md and STEM.png in `out` (the plot is left out, and said so, when it cannot be drawn)."""
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / f"{stem}.json", "markdown": out / f"{stem}.md", "png": out / f"{stem}.png"}
    paths["json"].write_text(json.dumps(report, indent=1) + "\n")
    paths["markdown"].write_text((render_markdown or markdown)(report))
    why = (render_plot or plot)(report, paths["png"])
    written = {k: str(v) for k, v in paths.items()}
    if why is not None:
        del written["png"]
        report["plot"] = f"not written: {why}"
    return written
