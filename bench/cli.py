"""``resworld bench``: run the benchmark suite, write docs/BENCHMARKS.md and the JSON."""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

DEFAULT_MARKDOWN = "docs/BENCHMARKS.md"
DEFAULT_CHECKPOINT = Path("weights/tiny.safetensors")


def _sections(text: str) -> tuple[str, ...]:
    from bench.suite import SECTIONS

    names = tuple(s.strip() for s in text.replace(" ", ",").split(",") if s.strip())
    unknown = [n for n in names if n not in SECTIONS]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"unknown section(s) {unknown}; choose from {', '.join(SECTIONS)}")
    return names


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from bench.suite import SECTIONS

    parser.add_argument("--smoke", action="store_true", help="tiny sizes, one repetition, no official config (about a minute)")
    parser.add_argument("--json", required=True, metavar="FILE", help="write the whole run as JSON here")
    parser.add_argument("--markdown", default=DEFAULT_MARKDOWN, metavar="FILE", help="write the report here (default %(default)s)")
    parser.add_argument("--sections", type=_sections, default=tuple(SECTIONS),
                        help=f"comma-separated subset of: {', '.join(SECTIONS)} (default all)")
    parser.add_argument("--threads", type=int, default=None, help="threads for PyTorch, onnxruntime and the server (default: physical cores)")
    parser.add_argument("--repeats", type=int, default=None, help="timed calls per measurement (default 10, smoke 1)")
    parser.add_argument("--cache-dir", default="artifacts/bench", help="exports, quantised graphs, synthetic data (default %(default)s)")
    parser.add_argument("--tiny-checkpoint", default=None,
                        help=f"tiny weights (default {DEFAULT_CHECKPOINT} when it exists, else a seeded random init)")
    parser.add_argument("--ort-config", action="append", type=_entry, default=[], metavar="KEY=VALUE",
                        help="onnxruntime session config entry for every session of the run, servers included "
                        "(repeatable), e.g. session.intra_op.allow_spinning=0")
    parser.add_argument("--quiet", action="store_true", help="no progress lines on stderr")


def _entry(text: str) -> tuple[str, str]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    return key, value


def command_line(args: argparse.Namespace) -> str:
    """The canonical command that reproduces this run (printed at the top of the report)."""
    from bench.suite import SECTIONS

    parts = ["resworld", "bench"]
    if args.smoke:
        parts.append("--smoke")
    parts += ["--json", args.json]
    if args.markdown != DEFAULT_MARKDOWN:
        parts += ["--markdown", args.markdown]
    if tuple(args.sections) != tuple(SECTIONS):
        parts += ["--sections", ",".join(args.sections)]
    for flag, value in (("--threads", args.threads), ("--repeats", args.repeats), ("--tiny-checkpoint", args.tiny_checkpoint)):
        if value is not None:
            parts += [flag, str(value)]
    if args.cache_dir != "artifacts/bench":
        parts += ["--cache-dir", args.cache_dir]
    for key, value in args.ort_config:
        parts += ["--ort-config", f"{key}={value}"]
    return shlex.join(parts)


def run(args: argparse.Namespace) -> int:
    from bench.machine import default_threads
    from bench.report import markdown
    from bench.suite import BenchOptions, run_suite

    checkpoint = Path(args.tiny_checkpoint) if args.tiny_checkpoint else (DEFAULT_CHECKPOINT if DEFAULT_CHECKPOINT.is_file() else None)
    if checkpoint is not None and not checkpoint.is_file():
        print(f"resworld bench: no checkpoint {checkpoint}", file=sys.stderr)
        return 2
    threads = args.threads or default_threads()
    options = BenchOptions.create(
        args.smoke, threads, args.repeats, cache_dir=Path(args.cache_dir), sections=tuple(args.sections), tiny_checkpoint=checkpoint,
        ort_config=tuple(args.ort_config),
    )
    log = (lambda line: None) if args.quiet else (lambda line: print(line, file=sys.stderr, flush=True))
    command = command_line(args)

    def write(doc: dict) -> None:
        doc.update(command=command, json_path=args.json, markdown_path=args.markdown)
        for path in (args.json, args.markdown):
            Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(doc, indent=2, default=_json_default) + "\n")
        Path(args.markdown).write_text(markdown(doc, command))

    doc, _ = run_suite(options, log, on_section=write)  # written after every section, then once complete
    write(doc)
    print(f"wrote {args.json} and {args.markdown}", file=sys.stderr)
    for key, t in doc["targets"].items():
        verdict = "-" if t["pass"] is None else ("pass" if t["pass"] else "FAIL")
        value = "-" if t["value"] is None else f"{t['value']:.2f}"
        print(f"{key:32s} {value:>8s}  target {t['target']:8s} {verdict}")
    return 1 if doc["errors"] else 0


def _json_default(x):
    import numpy as np

    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")
