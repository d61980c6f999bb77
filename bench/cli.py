"""``resworld bench``: run the benchmark suite, write the JSON and its Markdown report.

    resworld bench --write-docs              # the full run: docs/benchmarks.json + docs/BENCHMARKS.md
    resworld bench --smoke --json /tmp/b.json  # a check of the code: /tmp/b.json + /tmp/b.md
    resworld bench soak ...                  # the soak and overload run: docs/SOAK.md (bench/soak.py)
    resworld bench fleet ...                 # the store, failover and replica runs: docs/FLEET.md (bench/fleet.py)
    resworld bench chaos ...                 # every failure case on a real fleet: docs/FLEET.md "Chaos" (bench/chaos.py)
    resworld bench drive-loop ...            # the drive loop against the 1 s budget: docs/BENCHMARKS.md "drive-loop" (bench/drive_loop.py)
    resworld bench overhead ...              # the request path step by step: docs/BENCHMARKS.md "overhead" (bench/overhead.py)
    resworld bench gpu ...                   # CUDA and TensorRT providers vs PyTorch on a GPU: docs/BENCHMARKS-GPU.md (bench/gpu.py)

Only ``--write-docs`` writes the committed pages in docs/, and a smoke run may not
(its numbers are not measurements); any other run writes its Markdown beside its
JSON (``--markdown`` elsewhere).
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

DOCS_MARKDOWN = "docs/BENCHMARKS.md"
DOCS_JSON = "docs/benchmarks.json"
DEFAULT_CHECKPOINT = Path("weights/tiny.safetensors")


def _sections(text: str) -> tuple[str, ...]:
    from bench.suite import SECTIONS

    names = tuple(s.strip() for s in text.replace(" ", ",").split(",") if s.strip())
    unknown = [n for n in names if n not in SECTIONS]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"unknown section(s) {unknown}; choose from {', '.join(SECTIONS)}")
    return names


# resworld bench <name>: the runs that write their own pages, each module with add_arguments(parser) and run_command(args)
RUNS: dict[str, tuple[str, str]] = {
    "soak": ("bench.soak", "closed-loop soak, then open-loop overload, on a server it starts: docs/SOAK.md + docs/soak.json"),
    "fleet": ("bench.fleet", "store write-through, failover and one vs two replicas: docs/FLEET.md + docs/fleet.json"),
    "chaos": ("bench.chaos", "every failure case on a real fleet while sessions stream: docs/FLEET.md (Chaos) + docs/chaos.json"),
    "drive-loop": ("bench.drive_loop", "the drive loop's planner calls against the 1 s budget: docs/BENCHMARKS.md (drive-loop) + docs/drive-loop.json"),
    "overhead": ("bench.overhead", "the service's own cost per request, one server per request-path step, side by side: "
                 "docs/BENCHMARKS.md (overhead) + docs/overhead.json"),
    "gpu": ("bench.gpu", "onnxruntime CUDA/TensorRT vs PyTorch eager/compile on one GPU: docs/BENCHMARKS-GPU.md + docs/benchmarks-gpu.json"),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    import importlib

    from bench.suite import SECTIONS

    runs = parser.add_subparsers(dest="run", metavar="{" + ",".join(RUNS) + "}", help="a run of its own (without one: the suite)")
    for name, (module, text) in RUNS.items():
        importlib.import_module(module).add_arguments(runs.add_parser(name, help=text, description=text))

    parser.add_argument("--smoke", action="store_true", help="tiny sizes, one repetition, no official config (about a minute)")
    parser.add_argument("--json", default=None, metavar="FILE", help=f"write the whole run as JSON here (--write-docs: {DOCS_JSON})")
    parser.add_argument("--markdown", default=None, metavar="FILE",
                        help=f"write the report here (default: beside the JSON, FILE.md; --write-docs: {DOCS_MARKDOWN})")
    parser.add_argument("--write-docs", action="store_true",
                        help=f"a full run that rewrites the committed {DOCS_JSON} and {DOCS_MARKDOWN}")
    parser.add_argument("--sections", type=_sections, default=tuple(SECTIONS),
                        help=f"comma-separated subset of: {', '.join(SECTIONS)} (default all)")
    parser.add_argument("--threads", type=int, default=None, help="threads for PyTorch, onnxruntime and the server (default: physical cores)")
    parser.add_argument("--repeats", type=int, default=None, help="timed calls per measurement (default 10, smoke 1)")
    parser.add_argument("--cache-dir", default="artifacts/bench", help="exports, quantised graphs, synthetic data (default %(default)s)")
    parser.add_argument("--checkpoint", default=None,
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
    if args.write_docs:
        parts.append("--write-docs")
    json_path, markdown_path = output_paths(args)
    if json_path != (DOCS_JSON if args.write_docs else None):
        parts += ["--json", json_path]
    if markdown_path != default_markdown(json_path, args.write_docs):
        parts += ["--markdown", markdown_path]
    if tuple(args.sections) != tuple(SECTIONS):
        parts += ["--sections", ",".join(args.sections)]
    for flag, value in (("--threads", args.threads), ("--repeats", args.repeats), ("--checkpoint", args.checkpoint)):
        if value is not None:
            parts += [flag, str(value)]
    if args.cache_dir != "artifacts/bench":
        parts += ["--cache-dir", args.cache_dir]
    for key, value in args.ort_config:
        parts += ["--ort-config", f"{key}={value}"]
    return shlex.join(parts)


def default_markdown(json_path: str, write_docs: bool) -> str:
    return DOCS_MARKDOWN if write_docs else str(Path(json_path).with_suffix(".md"))


def output_paths(args: argparse.Namespace) -> tuple[str, str]:
    """(JSON path, Markdown path) of a run; ValueError naming the option when they are not allowed.

    The committed pages in docs/ are written by ``--write-docs`` only, and never by a smoke run.
    """
    if args.write_docs and args.smoke:
        raise ValueError("--write-docs: a smoke run's numbers are not measurements; it cannot rewrite docs/")
    json_path = args.json or (DOCS_JSON if args.write_docs else None)
    if json_path is None:
        raise ValueError("--json: required (or --write-docs for the full run that rewrites docs/)")
    markdown_path = args.markdown or default_markdown(json_path, args.write_docs)
    if not args.write_docs:
        docs = Path(DOCS_MARKDOWN).parent.resolve()
        for flag, path in (("--json", json_path), ("--markdown", markdown_path)):
            if Path(path).resolve().parent == docs:
                raise ValueError(f"{flag} {path}: docs/ is written by a full run with --write-docs only")
    return json_path, markdown_path


def run(args: argparse.Namespace) -> int:
    if args.run is not None:
        import importlib

        return int(importlib.import_module(RUNS[args.run][0]).run_command(args))
    from bench.machine import default_threads
    from bench.report import markdown, owned_sections, with_owned_sections
    from bench.suite import BenchOptions, run_suite

    try:
        json_path, markdown_path = output_paths(args)
    except ValueError as exc:
        print(f"resworld bench: error: {exc}", file=sys.stderr)
        return 2
    checkpoint = Path(args.checkpoint) if args.checkpoint else (DEFAULT_CHECKPOINT if DEFAULT_CHECKPOINT.is_file() else None)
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
        doc.update(command=command, json_path=json_path, markdown_path=markdown_path)
        for path in (json_path, markdown_path):
            Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(doc, indent=2, default=_json_default) + "\n")
        # the sections other runs wrote into the page stay, at the end
        old = Path(markdown_path).read_text() if Path(markdown_path).is_file() else ""
        Path(markdown_path).write_text(with_owned_sections(markdown(doc, command), owned_sections(old)))

    doc, _ = run_suite(options, log, on_section=write)  # written after every section, then once complete
    write(doc)
    print(f"wrote {json_path} and {markdown_path}", file=sys.stderr)
    for key, t in doc["targets"].items():
        verdict = {None: "-", "pass": "pass", "fail": "FAIL", "within noise": "within noise"}[t["verdict"]]
        value = "-" if t["value"] is None else f"{t['value']:.2f}"
        ci = "" if not t.get("ci95") else f"[{t['ci95'][0]:.2f}, {t['ci95'][1]:.2f}]"
        print(f"{key:34s} {value:>8s} {ci:>16s}  target {t['target']:8s} {verdict}")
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
