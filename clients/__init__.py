"""Clients of the ResWorld service: SDK, load tester and frame sources.

``from clients import ResWorldClient`` (and every other name of ``clients.sdk``)
works without importing torch or the synthetic world: the SDK is loaded on first
access, so ``import resworld_data.world`` stays numpy-only.
"""

from __future__ import annotations

import importlib
from typing import Any

_SDK = "clients.sdk"


def __getattr__(name: str) -> Any:
    sdk = importlib.import_module(_SDK)
    if name == "__all__":  # `from clients import *`
        return list(sdk.__all__)
    if name in sdk.__all__:
        return getattr(sdk, name)
    raise AttributeError(f"module 'clients' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(importlib.import_module(_SDK).__all__))
