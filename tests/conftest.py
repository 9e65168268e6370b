"""Shared pytest setup: benchmark tests run only when asked for with `-m bench`; torch runs on one thread; one
`uss-serve` process serves every test that needs a plain server."""

import importlib.util
import os
import sys

import pytest


@pytest.hookimpl(tryfirst=True)
def pytest_configure(config: pytest.Config) -> None:
    # Benchmarks time one thing at a time and print their figures (-s): no parallel workers for them.
    if "bench" in (config.getoption("-m") or "") and hasattr(config.option, "numprocesses"):
        config.option.numprocesses, config.option.dist = 0, "no"
    # Every `python -m ...` a test starts runs from the checkout: keep the working directory off its sys.path
    # (as `python -P` does) so that it imports the installed packages, as a user's would, not the source tree.
    os.environ["PYTHONSAFEPATH"] = "1"
    # torch._dynamo (imported lazily when an AdamW optimiser is built) segfaults when it is first loaded after
    # MuJoCo's EGL renderer has started in the same process; load it up front whenever torch is installed.
    if importlib.util.find_spec("torch") is not None:
        import torch._dynamo  # noqa: F401


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    markexpr = config.getoption("-m") or ""
    if "bench" in markexpr:
        return
    skip = pytest.mark.skip(reason="benchmark: run with `pytest -m bench`")
    for item in items:
        if item.get_closest_marker("bench") is not None:
            item.add_marker(skip)


@pytest.fixture(autouse=True, scope="session")
def one_torch_thread():
    """Small tensors on a shared 2-core machine: with 2 intra-op threads and the other core busy, OpenMP's
    spin-waits made a training step 25x slower (4.5 s against 0.18 s); one thread is the fast setting here.
    Only applied when a test module imported torch (the server and client suites never do)."""
    torch = sys.modules.get("torch")
    if torch is None:
        yield
        return
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="session")
def server():
    """One `uss-serve` on the test model (server_harness.model_file()) with the default flags and --threads 1 (so
    replies are reproducible to the bit), shared by the client, server and sim tests that need a plain server;
    modules that need other flags define their own `server`, and tests that stop or kill a server start their
    own. --max-sessions is raised from 16 since the sessions of many modules end only at the idle timeout."""
    from server_harness import ServerProcess

    with ServerProcess("--max-sessions", "256") as srv:
        yield srv
