"""The benchmarks of benchmarks/bench_core.py as tests, off by default:
`pytest -m bench tests/core/test_hot_path_bench.py`.

Each benchmark first checks that uss_serve.core and its baselines agree (so a test fails on a wrong
result); the timings and speed-ups are printed, never asserted (no timing thresholds in tests).
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

BENCH_FILE = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_core.py"
NAMES = ["resize", "jpeg", "roi_align", "bank"]  # bench_core.BENCHMARKS, checked below


@pytest.fixture(scope="module")
def bench_core():
    """The benchmark script as a module, loaded only when a benchmark runs (it imports torch and cv2)."""
    spec = importlib.util.spec_from_file_location("bench_core", BENCH_FILE)
    module = importlib.util.module_from_spec(spec)
    sys.modules["bench_core"] = module  # dataclasses look their module up while the file executes
    spec.loader.exec_module(module)
    assert sorted(module.BENCHMARKS) == sorted(NAMES)
    module.pin_threads()
    return module


@pytest.mark.bench
@pytest.mark.parametrize("name", NAMES)
def test_benchmark(bench_core, name, capsys):
    results = bench_core.BENCHMARKS[name](20)
    with capsys.disabled():
        for result in results:
            print("\n" + bench_core.report(result))
    for result in results:
        assert result.ours_ms > 0 and all(ms > 0 for ms in result.baselines_ms.values())
