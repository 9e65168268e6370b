"""`uss-bench --rate` results: a trial's figures per robot and pooled, whether the server held the fleet, the
capacity goal, and the fleet.json / fleet.md / fleet.png outputs (in the style of bench.json / .md / .png)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from uss_client import bench_report
from uss_client.bench_capacity import AT_LIMIT, BRACKETED, OUT_OF_TIME
from uss_client.bench_fleet import FleetRun, RobotStats
from uss_client.bench_report import fmt, frames_text, percentiles

# A robot is held when it gets at least this share of its frames answered: the rest may be replaced while a
# reply is late, but not so many that the robot steers on a visibly lower rate.
HOLD_RATE_FRACTION = 0.9
# What a two-core server is built for with the embedded default model and 3 views.
GOAL_FLEET_ROBOTS = 4
GOAL_FLEET_RATE_HZ = 10.0
GOAL_FLEET_P99_MS = 150.0


def _robot(index: int, s: RobotStats, seconds: float) -> dict[str, Any]:
    pct = percentiles(s.rtt_ms)
    return {
        "robot": index,
        "phase_s": round(s.phase_s, 4),
        "due": s.due,
        "sent": s.sent,
        "drops": s.drops,
        "results": s.results,
        "server_dropped": s.server_dropped,
        "timeouts": s.timeouts,
        "failed": s.failed,
        "deadline_misses": s.deadline_misses,
        "achieved_hz": round(s.results / seconds, 3) if seconds > 0 else 0.0,
        "rtt_ms": {"p50": pct["p50"], "p99": pct["p99"]},
        "age_ms_p99": percentiles(s.age_ms)["p99"],
        "errors": s.errors,
    }


def _verdict(trial: dict[str, Any], rate: float, max_p99_ms: float) -> list[str]:
    """Why the server did not hold this fleet (empty: it held)."""
    why = []
    if any(r["errors"] for r in trial["per_robot"]):
        why.append("errors")
    if trial["deadline_misses"]:
        why.append(f"{trial['deadline_misses']} deadline misses")
    p99 = trial["rtt_ms"]["p99"]
    if p99 is None or p99 > max_p99_ms:
        why.append(f"round trip p99 {fmt(p99)} ms > {max_p99_ms:g} ms")
    slowest = trial["achieved_hz"]["min"]
    if slowest < HOLD_RATE_FRACTION * rate:
        why.append(f"a robot got {slowest:g} Hz < {HOLD_RATE_FRACTION:.0%} of {rate:g} Hz")
    return why


def summarise_trial(run: FleetRun, max_p99_ms: float) -> dict[str, Any]:
    """One run of K robots: per robot, pooled over the fleet, and whether it held."""
    robots = [_robot(i, s, run.seconds) for i, s in enumerate(run.robots)]
    achieved = [r["achieved_hz"] for r in robots]
    totals = {
        k: sum(r[k] for r in robots)
        for k in ("due", "sent", "drops", "results", "server_dropped", "timeouts", "failed", "deadline_misses")
    }
    lag = [x for s in run.robots for x in s.lag_ms]
    trial = {
        "robots": len(robots),
        "rate_hz": run.rate,
        "deadline_s": run.deadline,
        "seconds": round(run.seconds, 3),
        **totals,
        "achieved_hz": {"min": min(achieved), "mean": round(float(np.mean(achieved)), 3), "max": max(achieved)},
        "rtt_ms": percentiles([x for s in run.robots for x in s.rtt_ms]),
        "age_ms": percentiles([x for s in run.robots for x in s.age_ms]),
        # How late the bench's own timers fired: large values mean the client, not the server, was short of CPU.
        "client_lag_ms": {"p99": percentiles(lag)["p99"], "max": round(max(lag), 3) if lag else None},
        "per_robot": robots,
    }
    trial["why_not"] = _verdict(trial, run.rate, max_p99_ms)
    trial["holds"] = not trial["why_not"]
    return trial


def progress_line(trial: dict[str, Any]) -> str:
    a, rtt = trial["achieved_hz"], trial["rtt_ms"]
    verdict = "holds" if trial["holds"] else "does not hold: " + "; ".join(trial["why_not"])
    return (
        f"uss-bench: {trial['robots']} robot(s) at {trial['rate_hz']:g} Hz: achieved {a['min']:g}-{a['max']:g} Hz, "
        f"round trip p50 {fmt(rtt['p50'])} ms p99 {fmt(rtt['p99'])} ms, drops {trial['drops']}, "
        f"deadline misses {trial['deadline_misses']} -> {verdict}"
    )


def fleet_goals(trials: list[dict[str, Any]], rate: float) -> list[dict[str, Any]]:
    """The capacity goal, judged on the trials run (only at the goal's rate)."""
    if rate != GOAL_FLEET_RATE_HZ or not trials:
        return []
    meets = [t["robots"] for t in trials if t["holds"] and t["rtt_ms"]["p99"] <= GOAL_FLEET_P99_MS]
    best = max(meets, default=0)
    return [
        {
            "goal": f">= {GOAL_FLEET_ROBOTS} robots at {GOAL_FLEET_RATE_HZ:g} Hz held with round trip p99 <= "
            f"{GOAL_FLEET_P99_MS:g} ms and no deadline misses",
            "value": best,
            "met": best >= GOAL_FLEET_ROBOTS,
        }
    ]


# --- outputs ------------------------------------------------------------------------------------------------------

_STOPPED = {
    BRACKETED: "{n} held and {m} did not",
    AT_LIMIT: "at least {n}: the most robots the search may try ({limit}) held",
    OUT_OF_TIME: "at least {n}: the time budget ran out before the search closed",
}


def capacity_sentence(capacity: dict[str, Any]) -> str:
    n, m = capacity["robots"], capacity["first_failing"]
    text = _STOPPED[capacity["stopped"]].format(n=n, m=m, limit=capacity["limit"])
    if capacity["stopped"] == OUT_OF_TIME and m is not None:
        text += f" ({m} did not hold)"
    return text


def markdown(report: dict[str, Any]) -> str:
    s = report["settings"]
    lines = [
        *bench_report.header_lines(report, "uss-bench fleet"),
        f"- load: robots open-loop at {s['rate_hz']:g} Hz each over WebSocket, latest frame wins, phases staggered; "
        f"{s['prompt']} prompt; {s['seconds']:g} s measured after {s['warmup']:g} s warm-up; frames "
        f"{frames_text(s)}",
        f"- held: no errors, no deadline misses (a reply over {s['deadline_s']:g} s after its frame's capture, or "
        f"none), round trip p99 <= {s['max_p99_ms']:g} ms, every robot >= {HOLD_RATE_FRACTION:.0%} of the rate",
        "",
    ]
    cap = report.get("capacity")
    if cap is not None:
        lines += [
            f"**Capacity: {cap['robots']} robot(s) at {s['rate_hz']:g} Hz** ({capacity_sentence(cap)}; "
            f"{len(report['trials'])} trials in {cap['elapsed_s']:.0f} s)."
        ]
        est = cap.get("estimate")
        if est:
            lines += [
                "",
                f"Estimate from one closed-loop stream (docs/FLEET.md's rule, steps per second / rate): "
                f"{est['fps']:.1f} steps/s / {s['rate_hz']:g} Hz = {est['robots']:.1f} robots; measured "
                f"capacity / estimate = {fmt(est['ratio'], 2)}",
            ]
        lines.append("")
    lines += [
        "| robots | held | achieved Hz min / mean | round trip p50 ms | p99 ms | age p99 ms | due | sent | drops "
        "| deadline misses | server dropped | failed | client lag p99 ms |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for t in sorted(report["trials"], key=lambda t: t["robots"]):
        a = t["achieved_hz"]
        lines.append(
            f"| {t['robots']} | {'yes' if t['holds'] else 'no'} | {a['min']:.2f} / {a['mean']:.2f} "
            f"| {fmt(t['rtt_ms']['p50'])} | {fmt(t['rtt_ms']['p99'])} | {fmt(t['age_ms']['p99'])} | {t['due']} "
            f"| {t['sent']} | {t['drops']} | {t['deadline_misses']} | {t['server_dropped']} | {t['failed']} "
            f"| {fmt(t['client_lag_ms']['p99'])} |"
        )
    if cap is None and report["trials"]:
        lines += [
            "",
            "| robot | phase s | achieved Hz | p50 ms | p99 ms | drops | deadline misses |",
            "|---|---|---|---|---|---|---|",
        ]
        for r in report["trials"][0]["per_robot"]:
            lines.append(
                f"| {r['robot']} | {r['phase_s']:.3f} | {r['achieved_hz']:.2f} | {fmt(r['rtt_ms']['p50'])} "
                f"| {fmt(r['rtt_ms']['p99'])} | {r['drops']} | {r['deadline_misses']} |"
            )
    if report["goals"]:
        lines += ["", "Goals (set for the embedded default model on two CPU cores with 3 views):", ""]
        lines += [f"- [{'x' if g['met'] else ' '}] {g['goal']}: {g['value']}" for g in report["goals"]]
    errors = [(t["robots"], r["robot"], e) for t in report["trials"] for r in t["per_robot"] for e in r["errors"]]
    if errors:
        lines += ["", "Errors:", ""] + [f"- {k} robots, robot {i}: {e}" for k, i, e in errors[:20]]
    return "\n".join(lines) + "\n"


def plot(report: dict[str, Any], path: Path) -> str | None:
    """Achieved rate and round-trip p50/p99 against the number of robots, with the rate and the deadline drawn.
    Returns why no plot was written, or None."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return "matplotlib is not installed (pip install 'uss-client[bench]')"
    s = report["settings"]
    trials = sorted(report["trials"], key=lambda t: t["robots"])
    k = [t["robots"] for t in trials]
    held = [t["holds"] for t in trials]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.5))
    ax1.plot(k, [t["achieved_hz"]["mean"] for t in trials], "o-", label="mean per robot")
    ax1.plot(k, [t["achieved_hz"]["min"] for t in trials], "v--", label="slowest robot")
    ax1.axhline(s["rate_hz"], color="grey", linestyle="--", linewidth=1, label=f"{s['rate_hz']:g} Hz asked")
    ax1.set_ylim(bottom=0)
    ax1.set_xlabel("robots")
    ax1.set_ylabel("replies per second per robot")
    ax1.set_title("Achieved rate")
    ax1.legend(loc="lower left", fontsize=8)
    ax2.plot(k, [t["rtt_ms"]["p50"] for t in trials], "o-", label="p50")
    ax2.plot(k, [t["rtt_ms"]["p99"] for t in trials], "s-", label="p99")
    deadline_ms = s["deadline_s"] * 1000.0
    ax2.axhline(deadline_ms, color="red", linestyle="--", linewidth=1, label=f"deadline {deadline_ms:g} ms")
    if s["max_p99_ms"] != deadline_ms:
        ax2.axhline(
            s["max_p99_ms"], color="grey", linestyle=":", linewidth=1, label=f"p99 bound {s['max_p99_ms']:g} ms"
        )
    for x, ok, t in zip(k, held, trials, strict=True):
        if not ok and t["rtt_ms"]["p99"] is not None:
            ax2.annotate("x", (x, t["rtt_ms"]["p99"]), color="red", ha="center", va="bottom")
    ax2.set_ylim(bottom=0)
    ax2.set_xlabel("robots (x: not held)")
    ax2.set_ylabel("round trip, client clock (ms)")
    ax2.set_title("Round trip")
    ax2.legend(loc="best", fontsize=8)
    for ax in (ax1, ax2):
        ax.set_xticks(k)
    cap = report.get("capacity")
    fig.suptitle(
        f"uss-bench fleet: {report['model'].get('file')} ({report['model'].get('config')}), {report['views']} views, "
        f"{report['machine'].get('cpu')}" + (f"; capacity {cap['robots']} robot(s)" if cap else ""),
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return None


def write_outputs(report: dict[str, Any], out: Path) -> dict[str, str]:
    """fleet.json, fleet.md and fleet.png in `out`."""
    return bench_report.write_outputs(report, out, "fleet", markdown, plot)
