"""Training-curve PNG: one panel per loss term (and the learning rate), raw values and a moving average."""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: training runs headless
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

TERMS = ("total", "waypoint", "presence", "world_model", "token", "attention", "position", "lr")
AUXILIARY = ("token", "attention", "position")  # drawn only when logged and switched on (not all zero)


def moving_average(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over up to `window` values (shorter at the start, so it has the input's length)."""
    if window < 1:
        raise ValueError(f"window: expected >= 1, got {window}")
    cumulative = np.cumsum(np.insert(np.asarray(values, dtype=np.float64), 0, 0.0))
    idx = np.arange(1, len(values) + 1)
    start = np.maximum(0, idx - window)
    return (cumulative[idx] - cumulative[start]) / (idx - start)


def plot_curves(
    history: list[dict], path: str | os.PathLike, title: str = "", terms: tuple[str, ...] | None = None
) -> Path:
    """Write `history` (one dict per step: "step" and the terms) as a PNG, one panel per term; returns the
    path. terms None = uss-train's TERMS (the auxiliary ones only when logged and not all zero)."""
    if not history:
        raise ValueError("history: expected at least one logged step, got none")
    required = terms if terms is not None else tuple(t for t in TERMS if t not in AUXILIARY)
    missing = [t for t in ("step", *required) if t not in history[0]]
    if missing:
        raise ValueError(f"history: entries lack {missing} (expected keys step, {', '.join(required)})")
    if terms is None:
        used = {t for t in AUXILIARY if t in history[0] and any(h[t] != 0 for h in history)}
        terms = tuple(t for t in TERMS if t not in AUXILIARY or t in used)
    steps = np.array([h["step"] for h in history])
    window = max(1, len(history) // 50)
    fig, axes = plt.subplots(1, len(terms), figsize=(4 * len(terms), 3.2))
    for ax, term in zip(axes, terms, strict=True):
        values = np.array([h[term] for h in history], dtype=np.float64)
        ax.plot(steps, values, color="0.75", linewidth=0.6, label="per step")
        if term != "lr":
            ax.plot(steps, moving_average(values, window), color="C0", linewidth=1.4, label=f"mean of {window}")
            ax.legend(fontsize=7)
        ax.set_title(term.replace("_", " "))
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
