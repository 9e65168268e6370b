"""`uss-bench --find-capacity`: the most robots one server holds at the control rate, found by trials.

The number of robots doubles from 1 while every trial holds, then the gap between the largest that held and the
smallest that failed is bisected. The search stops when that gap is closed, when it reaches the most robots it
may try (the server's session limit, or --streams), or when the next trial would overrun the time budget; the
result says which, since the last two only bound the capacity from below. Trials on a shared machine are noisy
and need not be monotonic in K: the report keeps every trial, not only the verdict.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

BRACKETED = "bracketed"  # K held and K+1 failed
AT_LIMIT = "limit"  # the most robots it may try held
OUT_OF_TIME = "budget"  # the time budget ran out first


@dataclass
class Search:
    capacity: int  # most robots that held (0: not even one)
    first_failing: int | None  # fewest robots that failed, if any did
    stopped: str  # BRACKETED, AT_LIMIT or OUT_OF_TIME
    trials: list[dict[str, Any]] = field(default_factory=list)  # in the order run
    elapsed_s: float = 0.0


def _next_robots(held: int, failed: int | None, limit: int) -> int | None:
    """The next K to try, or None when the search is over (bracketed or at the limit)."""
    if failed is None:
        return None if held >= limit else min(max(2 * held, 1), limit)
    return None if failed - held <= 1 else (held + failed) // 2


def find_capacity(
    trial: Callable[[int], dict[str, Any]],
    limit: int,
    budget_s: float,
    trial_s: float,
    clock: Callable[[], float] = time.monotonic,
) -> Search:
    """Run `trial(K)` (a summary with a boolean "holds") for K = 1, 2, 4, ... then bisect, within `budget_s`.

    trial_s: the expected length of one trial (its warm-up and window), for the budget check before the first;
    after that the longest trial so far is the estimate."""
    began = clock()
    held, failed = 0, None
    trials: list[dict[str, Any]] = []
    longest = trial_s
    stopped = AT_LIMIT
    while True:
        k = _next_robots(held, failed, limit)
        if k is None:
            stopped = AT_LIMIT if failed is None else BRACKETED
            break
        if clock() - began + longest > budget_s:
            stopped = OUT_OF_TIME
            break
        started = clock()
        result = trial(k)
        longest = max(longest, clock() - started)
        trials.append(result)
        if result["holds"]:
            held = max(held, k)
        else:
            failed = k if failed is None else min(failed, k)
    return Search(held, failed, stopped, trials, round(clock() - began, 3))
