"""schemathesis against the real server's /openapi.json: every check, bounded examples, 0 failures.

The expected statuses of two checks are set in ``tests/service/schemathesis.toml`` (and why).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from resworld_fleet.process import ServerProcess
from tests.service.conftest import SERVER_SETTINGS

CONFIG = Path(__file__).with_name("schemathesis.toml")


def test_schemathesis_finds_nothing(warp_model):
    with ServerProcess(warp_model.model_dir, {**SERVER_SETTINGS, "RESWORLD_MAX_BATCH_SIZE": "2"}) as server:
        run = subprocess.run(
            [
                sys.executable, "-m", "schemathesis.cli", "--config-file", str(CONFIG),
                "run", f"{server.url}/openapi.json", "--checks", "all",
                "--max-examples", "25", "--seed", "7", "--no-shrink", "--request-timeout", "60",
            ],
            capture_output=True, text=True, timeout=420,
        )  # fmt: skip
        log = server.log_tail(5000)
    out = run.stdout + run.stderr
    assert run.returncode == 0, out[-6000:]
    assert " passed" in out and "failure" not in out.split("SUMMARY")[-1].lower(), out[-3000:]
    assert "Traceback" not in log, log
