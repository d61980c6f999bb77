"""The benchmark's ``resworld serve``: ``resworld_fleet.process.ServerProcess`` with extra onnxruntime session entries."""

from __future__ import annotations

import sys
from pathlib import Path

from resworld_fleet.process import ServerProcess as _ServerProcess


class ServerProcess(_ServerProcess):
    """``with ServerProcess(model_dir, settings, {"session.intra_op.allow_spinning": "0"}) as server: ...``.

    ``session_config`` adds onnxruntime session entries the service has no setting
    for, and ``runtime_fields`` overrides ``RuntimeOptions`` fields (the CPU arena),
    through ``bench/serve_patched.py``; without either it is the plain server.
    """

    def __init__(
        self,
        model_dir: Path,
        settings: dict[str, str] | None = None,
        session_config: dict[str, str] | None = None,
        ready_timeout_s: float = 180.0,
        runtime_fields: dict[str, str] | None = None,
    ):
        self.session_config = dict(session_config or {})
        self.runtime_fields = dict(runtime_fields or {})
        launcher = None
        if self.session_config or self.runtime_fields:
            extra = [arg for k, v in self.session_config.items() for arg in ("--session-config", f"{k}={v}")]
            extra += [arg for k, v in self.runtime_fields.items() for arg in ("--runtime", f"{k}={v}")]
            launcher = [sys.executable, "-m", "bench.serve_patched", *extra, "--"]
        super().__init__(model_dir, settings, launcher=launcher, ready_timeout_s=ready_timeout_s)
