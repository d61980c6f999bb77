"""The README's first-request steps, run in the order they are written, against a real server.

Extracts the shell commands and the Python snippet of "A first request", points them
at a ``resworld serve`` of a tiny exported model on a free port (instead of
127.0.0.1:8000) and at a temporary directory (instead of /tmp), and checks that every
step succeeds: each curl prints a plan reply, not an error envelope.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from resworld_fleet.process import ServerProcess

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
README_URL = "http://127.0.0.1:8000"


def first_request_steps(text: str) -> list[tuple[str, str]]:
    """("bash", command) per shell command and ("python", source) per snippet, in README order."""
    section = text.split("## A first request", 1)[1].split("\n## ", 1)[0]
    steps = []
    for lang, body in re.findall(r"```(bash|python)\n(.*?)```", section, flags=re.S):
        if lang == "python":
            steps.append(("python", body))
            continue
        for command in body.replace("\\\n", " ").splitlines():
            command = command.split("  #", 1)[0].strip()  # the README's trailing comments
            if command:
                steps.append(("bash", command))
    return steps


@pytest.fixture(scope="module")
def server(tmp_path_factory) -> Iterator[ServerProcess]:
    import torch  # noqa: F401  (the export needs it; a missing torch fails, not skips)
    from export.exporter import export_model
    from model.config import get_config

    out = tmp_path_factory.mktemp("readme-tiny")
    export_model(get_config("tiny"), out, seed=0, validate=False, log=None, exporter="torchscript")
    with ServerProcess(out, {"RESWORLD_INTRA_OP_THREADS": "2"}) as srv:
        yield srv


def test_the_readme_has_the_steps_it_promises() -> None:
    kinds = [kind for kind, _ in first_request_steps(README.read_text())]
    assert kinds == ["bash", "bash", "bash", "bash", "python"]


def test_first_request_steps_run_in_order(server: ServerProcess, tmp_path: Path) -> None:
    def localise(text: str) -> str:
        return text.replace(README_URL, server.url).replace("/tmp/", f"{tmp_path}/")

    replies = []
    for kind, source in first_request_steps(README.read_text()):
        if kind == "bash":
            done = subprocess.run(["bash", "-o", "pipefail", "-c", localise(source)], cwd=ROOT, capture_output=True,
                                  text=True, timeout=120)
            assert done.returncode == 0, f"{source}\n{done.stdout}\n{done.stderr}"
            if source.startswith("curl"):
                reply = json.loads(done.stdout)
                assert "error" not in reply, f"{source}: {reply}"
                replies.append(reply["results"][0])
        else:
            done = subprocess.run([sys.executable, "-c", localise(source)], cwd=ROOT, capture_output=True, text=True,
                                  timeout=300)
            assert done.returncode == 0, f"python snippet failed:\n{done.stdout}\n{done.stderr}"
            lines = done.stdout.strip().splitlines()
            assert len(lines) == 41 and lines[0].startswith("0.0 ")  # every keyframe of the 20 s scene
    first, second = replies
    assert first["session_id"] == second["session_id"] == "car-1"
    assert len(first["final_waypoints"]) == 6
    # the second curl continued the session: its history came from the cache, not stand-ins
    assert any(not slot["stand_in"] for slot in second["history"]["frames"][1:])
    assert all(slot["stand_in"] for slot in first["history"]["frames"][1:])
