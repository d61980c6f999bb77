"""The export tests' default model: ``tiny_export`` is tiny, warp mode, GridSample.

Every other (temporal mode, deform op) comes from ``export_tiny`` (tests/conftest.py),
the session's one cache of seeded random-init tiny exports.
"""

from __future__ import annotations

import pytest

from tests.conftest import TinyExport


@pytest.fixture(scope="session")
def tiny_export(export_tiny) -> TinyExport:
    """The shipped default: tiny, warp mode, GridSample."""
    return export_tiny("warp", "gridsample")
