"""Fleet figures (off by default: `pytest -m bench tests/server/test_fleet_bench.py -s`): the loopback fleet of
tests/server/test_fleet.py, timed. Printed as JSON lines: how soon each robot of a killed replica is tracking again,
what a session's prompt encoding costs of that, and the deadline stops of the robots on the other replica."""

import asyncio
import contextlib
import json
import time

import pytest
from server_harness import model_config, model_file
from test_fleet import _opening, killed_replica_run, needs_haproxy, rolling_run
from uss_client.connection import SessionClient


@pytest.mark.bench
@needs_haproxy
@pytest.mark.parametrize("robots", [4, 6])
def test_failover_times(fleet, tmp_path, robots):
    """Replica r1 killed under `robots` robots (all on r2 afterwards: on a 2-core host 4 are within its capacity,
    6 are not): how soon its robots stopped and tracked again, and the other replica's robots' deadline stops."""
    views = model_config(model_file()).views
    killed_at, runs = killed_replica_run(fleet, views, tmp_path, count=robots)
    recovered, stopped, deadline_stops = [], [], 0
    for run in runs:
        if run.replica_at(killed_at) == "r1":
            recovered.append(
                next(r["t"] for r in run.results() if r["t"] > killed_at and r["session"].startswith("r2-")) - killed_at
            )
            stopped.append(next(e["at"] for e in run.events("watchdog") if e["t"] > killed_at) - killed_at)
        else:
            deadline_stops += sum(e["reason"] == "deadline" for e in run.events("watchdog") if e["t"] > killed_at)
    print(
        json.dumps(
            {
                "robots": robots,
                "killed_replica_robots": len(recovered),
                "tracking_again_s": sorted(recovered),
                "stopped_after_s": sorted(stopped),
                "other_replica_deadline_stops": deadline_stops,
            }
        )
    )


@pytest.mark.bench
@needs_haproxy
def test_prompt_encoding_share_of_a_start(fleet):
    """What carrying the encoded prompt to a new replica could save: the start's prompt_ms, against its total."""
    lb, _ = fleet
    views = model_config(model_file()).views

    async def go():
        out = []
        for i in range(10):
            client = SessionClient(lb.http)
            began = time.perf_counter()
            reply = await client.open(_opening(views, i))
            wall = (time.perf_counter() - began) * 1000
            timing = reply["result"]["server_timing"]
            out.append((timing["prompt_ms"], timing["total_ms"], wall))
            await client.close()
        return out

    rows = asyncio.run(go())[2:]  # the first starts warm the connection and the graphs up
    print(
        json.dumps(
            {
                "prompt_ms": sorted(r[0] for r in rows),
                "start_total_ms": sorted(r[1] for r in rows),
                "connect_and_start_ms": sorted(round(r[2], 1) for r in rows),
            }
        )
    )


@pytest.mark.bench
@needs_haproxy
@pytest.mark.parametrize("robots", [4, 6])
def test_rolling_restart_stops(fleet, tmp_path, robots):
    """Replica r1 killed and replaced, then r2 drained, under `robots` robots (all on one replica in between: on
    a 2-core host 4 are within its capacity, 6 are not): each robot's watchdog stops in the 5 s before and after
    the drain began, with how long each lasted (until the robot's next result), and how soon each had moved."""
    views = model_config(model_file()).views
    with contextlib.ExitStack() as stack:
        _, drained_at, runs, _, _ = rolling_run(fleet, views, tmp_path, stack, count=robots)
    moved = [next(e["t"] for e in run.events("moved")) - drained_at for run in runs]

    def stops(begin: float, end: float) -> dict:
        """The watchdog stops in [begin, end) and how long the longest lasted (until the robot's next result)."""
        lasted = []
        for run in runs:
            results = [r["t"] for r in run.results()]
            for stop in (e for e in run.events("watchdog") if begin <= e["at"] < end):
                lasted.append(next((t for t in results if t > stop["at"]), end) - stop["at"])
        return {
            "stops": len(lasted),
            "longest_s": max(lasted, default=0.0),
            "over_one_deadline": sum(x > 0.3 for x in lasted),
        }

    window = 5.0  # seconds: the same length before the drain (all six robots on r2) and during it
    print(
        json.dumps(
            {
                "robots": robots,
                "moved_after_s": sorted(moved),
                "before_drain": stops(drained_at - window, drained_at),
                "during_drain": stops(drained_at, drained_at + window),
            }
        )
    )
