"""``python -m bench.serve_patched [--session-config KEY=VALUE] [--runtime FIELD=VALUE] ... -- <resworld serve args>``.

Runs ``resworld serve`` with extra onnxruntime session config entries added to
every session the service builds (``resworld_runtime.loader.session_options``), and with
``resworld_runtime.loader.RuntimeOptions`` fields overridden there (``--runtime
enable_cpu_mem_arena=false``). The benchmark uses this to measure what a setting
would change (e.g. ``session.intra_op.allow_spinning=0``, the CPU arena) whatever
the service's own settings wire through.
"""

from __future__ import annotations

import dataclasses
import sys
from typing import Any


def _typed(cls: type, fields: dict[str, str]) -> dict[str, Any]:
    """``FIELD=VALUE`` strings as the dataclass fields' types (bool, int, str); unknown fields refused."""
    defaults = {f.name: getattr(cls(), f.name) for f in dataclasses.fields(cls)}
    out: dict[str, Any] = {}
    for name, text in fields.items():
        if name not in defaults:
            raise SystemExit(f"--runtime {name}: not a RuntimeOptions field ({', '.join(defaults)})")
        default = defaults[name]
        if isinstance(default, bool):
            if text.lower() not in ("true", "false", "1", "0"):
                raise SystemExit(f"--runtime {name}: expected true or false, got {text!r}")
            out[name] = text.lower() in ("true", "1")
        elif isinstance(default, int):
            out[name] = int(text)
        elif isinstance(default, str):
            out[name] = text
        else:
            raise SystemExit(f"--runtime {name}: only bool, int and str fields can be set here")
    return out


def main(argv: list[str]) -> int:
    entries: dict[str, str] = {}
    fields: dict[str, str] = {}
    while argv and argv[0] in ("--session-config", "--runtime"):
        key, _, value = argv[1].partition("=")
        (entries if argv[0] == "--session-config" else fields)[key] = value
        argv = argv[2:]
    if argv and argv[0] == "--":
        argv = argv[1:]

    import resworld_runtime.loader as runtime

    original = runtime.session_options

    overrides = _typed(runtime.RuntimeOptions, fields)

    def patched(options, manifest=None):
        so = original(dataclasses.replace(options, **overrides), manifest)
        for key, value in entries.items():
            so.add_session_config_entry(key, value)
        return so

    runtime.session_options = patched
    import argparse

    from service import cli as serve_cli

    parser = argparse.ArgumentParser(prog="resworld serve")
    serve_cli.add_arguments(parser)
    return int(serve_cli.run(parser.parse_args(argv)) or 0)


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
