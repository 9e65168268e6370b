"""Shared pytest setup: benchmark tests run only when asked for with `-m bench`."""

import pytest


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    markexpr = config.getoption("-m") or ""
    if "bench" in markexpr:
        return
    skip = pytest.mark.skip(reason="benchmark: run with `pytest -m bench`")
    for item in items:
        if "bench" in item.keywords:
            item.add_marker(skip)
