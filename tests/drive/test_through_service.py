"""``resworld drive`` with the served methods: in process, through a server, through a fleet losing a replica.

The model is the seeded random-init tiny export (``export_tiny``): its plans drive
nowhere sensible, but they are the same plans wherever it is served, which is what
these tests check. Two short episodes (1.5 s: three replanning steps) in a small world.

* a run through a real ``resworld serve`` gives the JSON of the run in process;
* a run through a fleet (redis-server, two replicas, nginx) whose replica holding the
  first episode's session is SIGKILLed after that episode's second frame gives the same
  JSON too: the next frame is served by the other replica from the store.

nginx and redis-server are Debian packages; these tests fail, not skip, without them.
"""

from __future__ import annotations

import json
import os
import signal

import httpx
import pytest

from clients.sdk import FrameResult, PlanFrame
from resworld_drive.cli import DriveConfig, run_drive
from resworld_drive.planners import ServiceConnection, ServiceTarget
from resworld_drive.report import LATENCY_FIELDS, PDM_FIELDS
from resworld_fleet.process import ServerProcess, free_port
from resworld_fleet.router import MissingProgram
from resworld_fleet.supervisor import Fleet, FleetConfig
from tests.drive.test_cli import SMALL_WORLD

THREADS = {"RESWORLD_INTRA_OP_THREADS": "1"}  # the in-process runs use one thread too: same kernels, same bits
CONFIG = DriveConfig(scenes=2, seed=11, methods=("model", "prior"), timeout_s=1.5, route_length_m=150.0,
                     world=SMALL_WORLD, pdm_every=16)


def comparable(summary: dict) -> dict:
    """The summary less what measures time and where the service ran."""
    out = json.loads(json.dumps(summary))
    for row in out["rows"]:
        for name in LATENCY_FIELDS:
            row.pop(name)
    out["service"].pop("where")
    return out


@pytest.fixture(scope="module")
def tiny(export_tiny):
    return export_tiny("warp")


@pytest.fixture(scope="module")
def in_process(tiny) -> dict:
    return run_drive(CONFIG, ServiceTarget(model_dir=tiny.model_dir, intra_op_threads=1)).summary


def test_served_equals_in_process(tiny, in_process):
    with ServerProcess(tiny.model_dir, THREADS) as server:
        served = run_drive(CONFIG, ServiceTarget(url=server.url)).summary
    assert served["service"]["where"] == "url" and in_process["service"]["where"] == "in_process"
    assert comparable(served) == comparable(in_process)
    rows = {r["method"]: r for r in in_process["rows"]}
    assert rows["model"]["planner_calls"] == 2 * 3 + rows["model"]["pdm_starts"]
    for row in rows.values():
        for name in (*PDM_FIELDS, "driving_score", "route_completion", "success_rate"):
            assert 0.0 <= row[name] <= 1.0, (row["method"], name)
    assert in_process["service"]["hash"] == tiny.manifest.model_hash and in_process["service"]["trained"] is False


class KillingConnection(ServiceConnection):
    """The real connection, which SIGKILLs the replica holding the first closed-loop
    ``model`` session once that session has committed two frames."""

    def __init__(self, target: ServiceTarget, fleet: Fleet):
        super().__init__(target)
        self.fleet = fleet
        self.victim: str | None = None
        self.after_kill: list[FrameResult] = []

    def plan(self, frame: PlanFrame) -> FrameResult:
        if self.victim is not None and frame.session_id == self.victim:
            result = super().plan(frame)
            self.after_kill.append(result)
            return result
        result = super().plan(frame)
        if self.victim is None and frame.session_id.endswith("-t0.model") and frame.timestamp == 0.5:
            owner = httpx.get(f"{self.fleet.router.url}/v1/sessions/{frame.session_id}", timeout=30).headers["x-replica-id"]
            (replica,) = [r for r in self.fleet.replicas if r.id == owner]
            os.kill(replica.server.pid, signal.SIGKILL)
            self.victim = frame.session_id
        return result


def test_a_fleet_losing_the_episodes_replica_gives_the_same_scores(tiny, in_process):
    settings = {**THREADS, "RESWORLD_MAX_BATCH_SIZE": "2", "RESWORLD_SWEEP_INTERVAL_S": "0.2"}
    config = FleetConfig(model_dir=tiny.model_dir, replicas=2, port=free_port(), replica_settings=settings)
    try:
        fleet = Fleet(config, log=lambda line: None).__enter__()
    except MissingProgram as exc:
        pytest.fail(str(exc))
    connections: list[KillingConnection] = []

    def connect(target: ServiceTarget) -> KillingConnection:
        connections.append(KillingConnection(target, fleet))
        return connections[-1]

    try:
        summary = run_drive(CONFIG, ServiceTarget(url=fleet.router.url), connect=connect).summary
    finally:
        fleet.__exit__(None, None, None)
    (conn,) = connections
    assert conn.victim == "ep-11-0-t0.model", "the replica was never killed"
    # the episode went on: its next frame came from the store on the surviving replica
    assert len(conn.after_kill) == 1 and conn.after_kill[0].history.source == "store"
    assert comparable(summary) == comparable(in_process)
