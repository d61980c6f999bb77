"""The chaos runner on a real small fleet: its rows, and that what must be zero is counted when it is not.

Two cheap cases on a fleet of two replicas: the same-frame races, and every replica
SIGKILLed at once (the router then answers 503 itself until one is back: real 5xx).
A plan off by more than the tolerance is injected through the comparison function
the runner takes, so the fleet and its replies stay real.
"""

from __future__ import annotations

import os
import signal
from dataclasses import fields

import pytest

from bench import chaos
from resworld_fleet.router import MissingProgram, find_program


def every_replica_sigkill(run: chaos.ChaosRun) -> None:
    victims = run.state()["replicas"]
    run.fault()
    for replica in victims:
        os.kill(replica["pid"], signal.SIGKILL)
    run.wait_for(lambda: run.serving() and not {r["pid"] for r in run.state()["replicas"]} & {r["pid"] for r in victims}, "every replica back")
    run.notes[run.case] = "both replicas killed"


@pytest.mark.timeout(150)
def test_a_small_chaos_run_counts_5xx_and_plans_off(export_tiny, monkeypatch):
    for name in ("nginx", "redis-server"):
        try:
            find_program(name, name)
        except MissingProgram as exc:
            pytest.fail(str(exc))
    monkeypatch.setenv("RESWORLD_INTRA_OP_THREADS", "1")
    cfg = chaos.ChaosConfig(model_dir=export_tiny("warp").model_dir, cases=("races",), replicas=2, sessions=2, races=2, settle_s=1.0,
                            heal_timeout_s=60.0, frame_deadline_s=60.0, scene_frames=4)  # fmt: skip

    def off_for_one_race_session(fleet: dict, reference: dict) -> float:
        # races=2: the race sessions chaos-race-0 and chaos-race-1 each send one frame, twice at once
        return chaos.plan_distance_m(fleet, reference) + (1.0 if fleet["session_id"] == "chaos-race-0" else 0.0)

    lines: list[str] = []
    doc = chaos.run(cfg, log=lines.append, compare=off_for_one_race_session, extra_cases={"every_replica_sigkill": every_replica_sigkill})
    rows = {r["case"]: r for r in doc["rows"]}
    assert list(rows) == ["races", "every_replica_sigkill"], lines
    assert all(set(r) == {f.name for f in fields(chaos.CaseRow)} for r in rows.values())

    races = rows["races"]
    assert races["plans_off"] == 1, races  # the injected mismatch, and only it
    assert races["frames_lost"] == 0, races["first_error"]
    assert races["replies"] >= 4 and races["note"] == "2/2 pairs answered with the same plan", races

    killed = rows["every_replica_sigkill"]
    assert killed["errors_5xx"] > 0 and killed["non_200"].get("503", 0) == killed["errors_5xx"], killed
    assert killed["frames_lost"] == 0 and killed["plans_off"] == 0, killed  # re-sent until answered, then planned right
    assert killed["resume_s"] is not None and killed["resume_s"] > 0, killed
    assert doc["frames_compared"] > 0 and doc["max_distance_m"] >= 1.0


def test_the_chaos_section_replaces_only_itself(tmp_path):
    page = tmp_path / "FLEET.md"
    page.write_text("# Fleet\n\n## Failover\n\nkept\n\n## Chaos\n\nold table\n\n## Later\n\nalso kept\n")
    chaos.write_section(page, "## Chaos\n\nnew table\n")
    assert page.read_text() == "# Fleet\n\n## Failover\n\nkept\n\n## Chaos\n\nnew table\n\n## Later\n\nalso kept\n"
    other = tmp_path / "OTHER.md"
    other.write_text("# Fleet\n\n## Failover\n\nkept\n")
    chaos.write_section(other, "## Chaos\n\nnew table\n")
    assert other.read_text() == "# Fleet\n\n## Failover\n\nkept\n\n## Chaos\n\nnew table\n"
    # `resworld bench fleet` rewrites the rest of the page and keeps this section as it is
    assert chaos.kept_section(page) == "## Chaos\n\nnew table\n\n" and chaos.kept_section(tmp_path / "none.md") == ""
    # the logs kept in the JSON name files, not this machine's directories
    assert chaos.scrub_paths("logs in /var/tmp/resworld-fleet-x1/router) at http://127.0.0.1:80/v1/plan") == "logs in router) at http://127.0.0.1:80/v1/plan"


def test_chaos_is_a_bench_subcommand():
    import argparse

    from bench import cli

    parser = argparse.ArgumentParser(prog="resworld bench")
    cli.add_arguments(parser)
    args = parser.parse_args(["chaos", "--cases", "races,scale", "--replicas", "2"])
    assert args.run == "chaos" and (args.cases, args.replicas) == ("races,scale", 2)
    assert vars(parser.parse_args(chaos.command_line(args).split()[2:])) == vars(args)
    with pytest.raises(ValueError, match="unknown"):
        chaos.ChaosConfig(cases=("nope",))
