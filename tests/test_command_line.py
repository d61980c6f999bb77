"""One spelling per concept across every ``resworld`` subcommand's flags.

Walks the parser of each entry of ``resworld_cli.SUBCOMMANDS`` (and their own
subcommands, ``resworld bench soak``): the exported model is ``--model-dir``, weights
are ``--checkpoint``, a duration says its unit, the frame rate of a stream is
``--frame-rate-hz`` with the same values everywhere, and the nuScenes table version is
not a bare ``--version``. A new subcommand is checked the day it is added, and every
flag that the README, docs/, the Makefile, the Dockerfile and deploy/ show after a
``resworld <subcommand>`` must exist.
"""

from __future__ import annotations

import argparse
import importlib
import re
from pathlib import Path

import pytest

from resworld_cli import SUBCOMMANDS

ROOT = Path(__file__).resolve().parents[1]

# words that make a flag a duration (or a point in time), whatever else it says
TIME_WORDS = ("timeout", "duration", "interval", "delay", "period", "deadline", "ttl", "latency", "wait")
# a help text that gives seconds or milliseconds as the unit of the value
TIME_UNIT_HELP = re.compile(r"(, s\b|\bin s\b|\bseconds?\b|, ms\b|\bmilliseconds?\b)")


def _parsers(name: str) -> dict[str, argparse.ArgumentParser]:
    """Command line -> parser of one subcommand and of its own subcommands (``resworld bench soak``)."""
    module, text = SUBCOMMANDS[name]
    parser = argparse.ArgumentParser(prog=f"resworld {name}", description=text)
    importlib.import_module(module).add_arguments(parser)
    found, todo = {}, [(f"resworld {name}", parser)]
    while todo:
        prog, p = todo.pop()
        found[prog] = p
        for action in p._actions:
            if isinstance(action, argparse._SubParsersAction):
                todo += [(f"{prog} {sub}", child) for sub, child in action.choices.items()]
    return found


def _flags(parsers: dict[str, argparse.ArgumentParser]) -> list[tuple[str, str, argparse.Action]]:
    """(command line, flag, action) of every long option."""
    return [
        (prog, flag, action)
        for prog, parser in parsers.items()
        for action in parser._actions
        for flag in action.option_strings
        if flag.startswith("--") and flag != "--help"
    ]


def _required_argv(parser: argparse.ArgumentParser) -> list[str]:
    """Placeholder values for a parser's required options (numbers where the type wants one)."""
    argv = []
    for action in parser._actions:
        if action.required and action.option_strings:
            argv += [action.option_strings[0], "1"]
    return argv


def _model_rule(prog: str, flag: str) -> list[str]:
    words = flag[2:].replace("_", "-").split("-")
    bad = []
    if {"model", "models", "onnx", "weights", "ckpt", "export"} & set(words) and flag != "--model-dir":
        bad.append(f"{prog} {flag}: an exported model is --model-dir")
    if "checkpoint" in words and flag != "--checkpoint" and words[-1] != "every":  # --checkpoint-every counts steps
        bad.append(f"{prog} {flag}: weights are --checkpoint")
    if "_" in flag:
        bad.append(f"{prog} {flag}: flags are spelled with dashes")
    return bad


def _duration_rule(prog: str, flag: str, action: argparse.Action) -> list[str]:
    timed = any(w in flag for w in TIME_WORDS) or TIME_UNIT_HELP.search(action.help or "")
    if timed and not (flag.endswith("-s") or flag.endswith("-ms")):
        return [f"{prog} {flag}: a duration ends in -s or -ms ({action.help!r})"]
    return []


def _rate_rule(prog: str, flag: str, parser: argparse.ArgumentParser) -> list[str]:
    if not {"rate", "rates", "hz", "fps"} & set(flag[2:].split("-")):
        return []
    # --request-rate is an arrival rate over all sessions (perf_analyzer's), not a stream's frame rate
    if flag == "--request-rate":
        return []
    if flag != "--frame-rate-hz":
        return [f"{prog} {flag}: a stream's frame rate is --frame-rate-hz"]
    required = _required_argv(parser)
    bad = []
    for text, value in (("2", 2.0), ("12", 12.0)):
        if parser.parse_args([*required, flag, text]).frame_rate_hz != value:
            bad.append(f"{prog} {flag} {text}: not {value} Hz")
    try:
        parser.parse_args([*required, flag, "12hz"])
        bad.append(f"{prog} {flag} 12hz: accepted (the value is a number of Hz)")
    except SystemExit:
        pass
    return bad


@pytest.mark.parametrize("name", sorted(SUBCOMMANDS))
def test_flags_follow_the_spelling_rules(name, capsys):
    parsers = _parsers(name)
    bad = []
    for prog, flag, action in _flags(parsers):
        bad += _model_rule(prog, flag) + _duration_rule(prog, flag, action) + _rate_rule(prog, flag, parsers[prog])
        if flag == "--version" and not isinstance(action, argparse._VersionAction):
            bad.append(f"{prog} --version: name what it versions (--nuscenes-version)")
    assert not bad, "\n".join(bad)


def test_the_shared_concepts_are_spelled_where_they_are_used():
    def takers(flag: str, names: tuple[str, ...]) -> set[str]:
        return {prog for name in names for prog, f, _ in _flags(_parsers(name)) if f == flag}

    assert takers("--frame-rate-hz", ("synth", "demo", "loadtest")) == {"resworld synth", "resworld demo", "resworld loadtest"}
    assert takers("--nuscenes-version", ("eval", "replay-nuscenes")) == {"resworld eval", "resworld replay-nuscenes"}
    assert takers("--checkpoint", ("export", "eval", "demo", "bench")) == {"resworld export", "resworld eval", "resworld demo", "resworld bench",
                                                                           "resworld bench gpu"}
    assert takers("--model-dir", ("serve", "fleet", "eval", "quantize", "demo", "bench")) == {
        "resworld serve", "resworld fleet", "resworld eval", "resworld quantize", "resworld demo", "resworld bench soak",
        "resworld bench fleet", "resworld bench chaos", "resworld bench drive-loop", "resworld bench overhead",
    }  # fmt: skip


def test_a_rule_breaker_is_caught():
    """The rules themselves: each old spelling is refused."""
    parser = argparse.ArgumentParser()
    parser.add_argument("--rate", choices=("keyframe", "12hz"))
    parser.add_argument("--timeout", type=float, help="per-request timeout, s")
    assert _model_rule("p", "--weights") and _model_rule("p", "--tiny-checkpoint") and _model_rule("p", "--model")
    assert not _model_rule("p", "--model-dir") and not _model_rule("p", "--checkpoint-every")
    assert _rate_rule("p", "--rate", parser) and _rate_rule("p", "--scene-rate", parser)
    timeout = next(a for a in parser._actions if a.dest == "timeout")
    assert _duration_rule("p", "--timeout", timeout) and not _duration_rule("p", "--timeout-s", timeout)


def _documented_commands() -> list[tuple[str, str, str]]:
    """(file, subcommand, the rest of the line) of every ``resworld <subcommand> ...`` the project shows."""
    files = [ROOT / "README.md", ROOT / "Makefile", ROOT / "Dockerfile", *sorted((ROOT / "docs").glob("*.md")),
             *sorted((ROOT / "deploy").rglob("*.yaml"))]  # fmt: skip
    found = []
    for path in files:
        for line in path.read_text().replace("\\\n", " ").splitlines():
            # up to the end of the inline code, a comment, a shell operator or a closing parenthesis
            for m in re.finditer(r"\bresworld ([a-z][a-z-]*)((?: +[^`#;&|)]*)?)", line):
                if m.group(1) in SUBCOMMANDS:
                    found.append((str(path.relative_to(ROOT)), m.group(1), m.group(2)))
    return found


def test_every_documented_flag_exists():
    commands = _documented_commands()
    assert len(commands) > 30 and {"serve", "export", "loadtest", "demo", "bench"} <= {sub for _, sub, _ in commands}
    known: dict[str, dict[str, set[str]]] = {}
    bad = []
    for path, sub, rest in commands:
        if sub not in known:
            known[sub] = {prog: {o for a in p._actions for o in a.option_strings} for prog, p in _parsers(sub).items()}
        words = rest.split()
        nested = f"resworld {sub} {words[0]}" if words else None
        allowed = known[sub][f"resworld {sub}"] | known[sub].get(nested, set())
        bad += [f"{path}: resworld {sub} ... {flag}" for flag in re.findall(r"--[a-z][a-z0-9-]*", rest) if flag not in allowed]
    assert not bad, "\n".join(bad)
