"""The layer contract: every package has its place, and the imports keep to it."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _contract() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]


def test_every_package_of_the_distribution_has_a_layer():
    config = _contract()
    packages = sorted(p.parent.name for p in ROOT.glob("*/__init__.py") if p.parent.name != "tests")
    assert sorted(config["root_packages"]) == packages
    layers = next(c for c in config["contracts"] if c["type"] == "layers")["layers"]
    placed = sorted(name.strip() for layer in layers for name in layer.split("|"))
    assert placed == packages, "a package without a layer can import anything"


def test_the_imports_keep_to_the_contract():
    lint = Path(sys.executable).with_name("lint-imports")
    done = subprocess.run([str(lint), "--no-cache"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-2000:]
    assert "BROKEN" not in done.stdout and "Contracts: " in done.stdout
