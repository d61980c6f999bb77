"""``python -m bench.serve_patched --session-config KEY=VALUE ... -- <resworld serve args>``.

Runs ``resworld serve`` with extra onnxruntime session config entries added to
every session the service builds (``export.runtime.session_options``). The service
has no setting for them; the benchmark uses this to measure what such a setting
would change (e.g. ``session.intra_op.allow_spinning=0``) before anyone adds it.
"""

from __future__ import annotations

import sys


def main(argv: list[str]) -> int:
    entries: dict[str, str] = {}
    while argv and argv[0] == "--session-config":
        key, _, value = argv[1].partition("=")
        entries[key] = value
        argv = argv[2:]
    if argv and argv[0] == "--":
        argv = argv[1:]

    import export.runtime as runtime

    original = runtime.session_options

    def patched(options, manifest=None):
        so = original(options, manifest)
        for key, value in entries.items():
            so.add_session_config_entry(key, value)
        return so

    runtime.session_options = patched
    from resworld.cli import main as cli_main

    return cli_main(["serve", *argv])


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
