"""The runtime tests' default model: ``tiny_export`` is tiny, warp mode, GridSample (see tests/export/conftest.py)."""

from tests.export.conftest import tiny_export  # noqa: F401  (the same session fixture, not a second export)
