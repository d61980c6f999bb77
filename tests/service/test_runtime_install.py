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
from tests.service.conftest import ROOT


def test_serve_extra_and_runtime_image_have_no_torch():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    serve = project["optional-dependencies"]["serve"]
    assert not [d for d in serve + project["dependencies"] if re.match(r"(torch|onnx\b|onnxscript)", d)], serve
    stage = (ROOT / "Dockerfile").read_text().split("AS runtime", 1)[1]
    runtime = "\n".join(line for line in stage.splitlines() if not line.lstrip().startswith("#"))  # instructions, not comments
    assert "'.[serve]'" in runtime and "torch" not in runtime.split("find_spec")[0]
    assert "USER resworld" in runtime and "HEALTHCHECK" in runtime and "COPY --from=export" in runtime


def test_fresh_serve_venv_starts_and_answers(tmp_path, warp_model):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    py = venv / "bin" / "python"
    subprocess.run([str(py), "-m", "pip", "install", "-q", f"{ROOT}[serve]"], check=True, timeout=900)
    probe = subprocess.run([str(py), "-c", "import torch"], capture_output=True, cwd=tmp_path)
    assert probe.returncode != 0, "the serve extra must not install torch"
    port = free_port()
    # configured as the image configures it: RESWORLD_* variables, no flags
    env = dict(os.environ, RESWORLD_MODEL_DIR=str(warp_model.model_dir), RESWORLD_PORT=str(port))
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
        assert info["hash"] == warp_model.manifest.model_hash
    finally:
        proc.terminate()
        proc.wait(timeout=30)
