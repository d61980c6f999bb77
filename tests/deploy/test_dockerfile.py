"""The Dockerfile's runtime stage holds what ``resworld serve`` imports and nothing that needs torch.

Docker does not run in the test suite; the Dockerfile is parsed instead: the files the
runtime stage copies, and the imports of every Python file among them.
"""

from __future__ import annotations

import argparse
import ast
import http.server
import json
import shlex
import subprocess
import sys
import threading
from pathlib import Path

from resworld_fleet.process import free_port

ROOT = Path(__file__).resolve().parents[2]
FIRST_PARTY = ("resworld", "resworld_data", "resworld_runtime", "model", "export", "service", "resworld_fleet", "clients", "resworld_cli", "bench")
TRAINING_ONLY = ("torch", "torchvision", "onnx", "onnxscript", "safetensors", "matplotlib", "tqdm")
# modules the CPU runtime image carries but never imports: they need the serve-gpu extra (onnx),
# and only io_binding (a device provider) reaches them
GPU_ONLY = ("resworld_runtime.device_graphs",)


def _stages() -> dict[str, list[str]]:
    """Stage name -> its instructions (continuation lines joined)."""
    lines, current = [], ""
    for raw in (ROOT / "Dockerfile").read_text().splitlines():
        line = raw.split(" #")[0].rstrip() if not raw.lstrip().startswith("#") else ""
        if not line:
            continue
        current += line[:-1] + " " if line.endswith("\\") else line
        if not line.endswith("\\"):
            lines.append(current.strip())
            current = ""
    stages: dict[str, list[str]] = {}
    name = None
    for line in lines:
        if line.upper().startswith("FROM "):
            words = line.split()
            name = words[3] if len(words) >= 4 and words[2].upper() == "AS" else words[1]
            stages[name] = []
        elif name is not None:
            stages[name].append(line)
    return stages


def _args(stage: list[str]) -> dict[str, str]:
    """The defaults of a stage's ``ARG NAME=default`` lines."""
    return dict(shlex.split(line)[1].split("=", 1) for line in stage if line.upper().startswith("ARG ") and "=" in line)


def _copied_sources(stage: list[str]) -> list[str]:
    """The build-context sources of a stage's COPY/ADD lines (``--from`` copies excluded), ARG defaults filled in."""
    sources = []
    defaults = _args(stage)
    for line in stage:
        for name, value in defaults.items():
            line = line.replace("${" + name + "}", value)
        words = shlex.split(line)
        if words[0].upper() not in ("COPY", "ADD"):
            continue
        flags = [w for w in words[1:] if w.startswith("--")]
        if any(f.startswith("--from") for f in flags):
            continue
        args = [w for w in words[1:] if not w.startswith("--")]
        sources += args[:-1]
    return sources


def _python_files(sources: list[str]) -> dict[str, Path]:
    """Module name -> file of every Python file the sources bring in."""
    files = {}
    for source in sources:
        path = ROOT / source
        for f in [path] if path.is_file() else sorted(path.rglob("*.py")):
            if f.suffix == ".py":
                rel = f.relative_to(ROOT).with_suffix("")
                parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
                files[".".join(parts)] = f
    return files


def _imports(path: Path) -> set[str]:
    """Every module a file imports, at any depth (function-level imports included)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module)
            out |= {f"{node.module}.{a.name}" for a in node.names}
    return out


def test_runtime_stage_copies_no_training_code():
    runtime = _stages()["runtime"]
    sources = _copied_sources(runtime)
    assert sources, "the runtime stage copies the service"
    model_dir = _args(runtime)["MODEL_DIR"]
    packages = [s.rstrip("/") for s in sources if s not in ("pyproject.toml", "README.md", model_dir)]
    # whole packages, never a list of files picked out of one
    assert all((ROOT / s).is_dir() and (ROOT / s / "__init__.py").is_file() and "/" not in s for s in packages), sources
    assert not set(packages) & {"bench", "clients", "weights", "model", "export", "resworld_data", "resworld_fleet"}, sources
    for module, path in _python_files(sources).items():
        if module in GPU_ONLY:
            continue
        bad = sorted(m for m in _imports(path) if m.split(".")[0] in TRAINING_ONLY)
        assert not bad, f"{path.relative_to(ROOT)} (copied into the runtime image) imports {bad}"


def test_runtime_stage_copies_every_module_the_service_imports():
    copied = _python_files(_copied_sources(_stages()["runtime"]))
    for module, path in copied.items():
        for imported in _imports(path):
            if imported.split(".")[0] not in FIRST_PARTY:
                continue
            # `from resworld_runtime import custom_ops` names a module, `from resworld_runtime.manifest import X` a name in one
            candidates = [imported, imported.rsplit(".", 1)[0]]
            if any(c in GPU_ONLY for c in candidates):
                continue
            assert any(c in copied for c in candidates), f"{path.relative_to(ROOT)} imports {imported}, which the runtime image lacks"


def test_runtime_stage_serves_the_exported_model_as_a_non_root_user():
    runtime = _stages()["runtime"]
    text = "\n".join(runtime)
    # the shipped export as it is in the repository: a manifest and its graphs, no checkpoint, no export stage
    assert list(_stages()) == ["runtime"]
    model_dir = ROOT / _args(runtime)["MODEL_DIR"]
    assert any(line.startswith("COPY") and line.endswith("${MODEL_DIR} /model") for line in runtime)
    assert (model_dir / "manifest.json").is_file() and not list(model_dir.glob("*.safetensors"))
    assert "USER 10001:10001" in text and "'.[serve]'" in text
    assert _env(runtime)["RESWORLD_MODEL_DIR"] == "/model"


def _env(stage: list[str]) -> dict[str, str]:
    """The variables a stage's ``ENV KEY=VALUE ...`` lines set."""
    env = {}
    for line in stage:
        words = shlex.split(line)
        if words[0].upper() == "ENV":
            env |= dict(w.split("=", 1) for w in words[1:])
    return env


def test_cmd_leaves_the_settings_to_env(monkeypatch):
    """CMD passes no flag, so ``ENV`` and ``docker run -e`` decide what the service serves and binds."""
    from service import cli as serve_cli

    runtime = _stages()["runtime"]
    cmd = json.loads(next(line for line in runtime if line.startswith("CMD"))[len("CMD"):])
    assert cmd[:2] == ["resworld", "serve"]
    parser = argparse.ArgumentParser()
    serve_cli.add_arguments(parser)
    env = _env(runtime) | {"RESWORLD_PORT": "9123"}  # what `docker run -e RESWORLD_PORT=9123` adds
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    settings = serve_cli.settings_from_args(parser.parse_args(cmd[2:]))
    assert (str(settings.model_dir), settings.host, settings.port) == ("/model", "0.0.0.0", 9123)


class _Ready(http.server.BaseHTTPRequestHandler):
    def do_GET(self) -> None:  # noqa: N802 (http.server's name)
        self.send_response(200 if self.path == "/readyz" else 404)
        self.end_headers()

    def log_message(self, *args) -> None:
        pass


def test_healthcheck_asks_the_port_resworld_port_names():
    line = next(line for line in _stages()["runtime"] if line.startswith("HEALTHCHECK"))
    words = shlex.split(line[line.index(" CMD ") + len(" CMD "):])
    assert words[:2] == ["python", "-c"], words
    server = http.server.ThreadingHTTPServer(("127.0.0.1", free_port()), _Ready)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        port = server.server_address[1]
        check = [sys.executable, "-c", words[2]]
        assert subprocess.run(check, env={"RESWORLD_PORT": str(port)}, capture_output=True, timeout=30).returncode == 0
        nobody = str(free_port())
        assert subprocess.run(check, env={"RESWORLD_PORT": nobody}, capture_output=True, timeout=30).returncode != 0
    finally:
        server.shutdown()
        server.server_close()
