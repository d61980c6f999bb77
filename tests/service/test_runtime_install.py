"""The runtime install: the ``serve`` extra in a fresh venv has no torch, starts and answers."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
import tomllib
import urllib.request
from pathlib import Path

from resworld_fleet.process import die_with_parent, free_port
from resworld_runtime.manifest import Manifest
from tests.service.conftest import ROOT

SHIPPED = ROOT / "weights" / "tiny-export"


def test_serve_extra_and_runtime_image_have_no_torch():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    serve = project["optional-dependencies"]["serve"]
    assert not [d for d in serve + project["dependencies"] if re.match(r"(torch|onnx\b|onnxscript)", d)], serve
    stage = (ROOT / "Dockerfile").read_text().split("AS runtime", 1)[1]
    runtime = "\n".join(line for line in stage.splitlines() if not line.lstrip().startswith("#"))  # instructions, not comments
    assert "'.[serve]'" in runtime and "torch" not in runtime.split("find_spec")[0]
    assert "USER 10001:10001" in runtime and "HEALTHCHECK" in runtime and "${MODEL_DIR} /model" in runtime


def test_make_serve_installs_no_torch_and_exports_nothing():
    """``make serve`` on a fresh clone: the serve extra and the shipped export, nothing else."""
    plan = subprocess.run(
        ["make", "-n", "-B", "serve"], cwd=ROOT, capture_output=True, text=True, check=True, env=dict(os.environ, MAKEFLAGS=""),
    ).stdout  # fmt: skip
    assert "'.[serve]'" in plan and "resworld serve --model-dir weights/tiny-export" in plan, plan
    assert "torch" not in plan and "resworld export" not in plan and "[dev]" not in plan, plan


def test_fresh_serve_venv_serves_the_shipped_export(tmp_path):
    """The runtime install alone (no torch) serves weights/tiny-export and plans the README's example frame."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    py = venv / "bin" / "python"
    subprocess.run([str(py), "-m", "pip", "install", "-q", f"{ROOT}[serve]"], check=True, timeout=900)
    probe = subprocess.run([str(py), "-c", "import torch"], capture_output=True, cwd=tmp_path)
    assert probe.returncode != 0, "the serve extra must not install torch"
    port = free_port()
    # configured as the image configures it: RESWORLD_* variables, no flags
    env = dict(os.environ, RESWORLD_MODEL_DIR=str(SHIPPED), RESWORLD_PORT=str(port))
    proc = subprocess.Popen(
        [str(venv / "bin" / "resworld"), "serve"], cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        preexec_fn=die_with_parent(),
    )  # fmt: skip
    try:
        deadline = time.time() + 120
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/readyz", timeout=2) as reply:
                    if reply.status == 200:
                        break
            except OSError:
                pass
            assert proc.poll() is None, proc.stdout.read().decode()
            assert time.time() < deadline, "service did not become ready"
            time.sleep(0.5)
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/v1/model", timeout=5) as reply:
            info = json.loads(reply.read())
        assert info["hash"] == Manifest.load(SHIPPED).model_hash and info["trained"] is True
        frame = tmp_path / "frame.json"
        subprocess.run([str(venv / "bin" / "resworld"), "example-request", "--out", str(frame)], cwd=tmp_path, check=True, timeout=120)
        request = urllib.request.Request(
            f"http://127.0.0.1:{port}/v1/plan", data=frame.read_bytes(), headers={"Content-Type": "application/json"},
        )  # fmt: skip
        with urllib.request.urlopen(request, timeout=60) as reply:
            plan = json.loads(reply.read())
        # the README's example car moves at about 7 m/s: its 3 s plan reaches well ahead
        waypoints = plan["results"][0]["final_waypoints"]
        assert waypoints[-1][1] > 5.0, waypoints
    finally:
        proc.terminate()
        proc.wait(timeout=30)
