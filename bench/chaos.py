"""``make chaos``: every failure the fleet heals, scripted on a real fleet while sessions stream.

    resworld bench chaos --model-dir artifacts/tiny                  # docs/FLEET.md "Chaos" + docs/chaos.json
    resworld bench chaos --cases replica_sigkill,races --markdown /tmp/c.md --json /tmp/c.json   # a quick check

A ``resworld fleet`` (``--replicas``, 3) runs as its own process, as a user starts it;
``--sessions`` (6) sessions stream synthetic-world frames through its router for the
whole run (``POST /v1/plan`` with ``X-Session-Id``, one frame every ``--interval-s``;
a frame whose reply is not 200 is sent again until it is, within ``frame_deadline_s``).
The cases run one after another on that fleet (:data:`CASES`):

- ``replica_sigkill``: the replica holding the first session is SIGKILLed;
- ``store_sigkill``: the store is SIGKILLed; the fleet restarts it empty;
- ``store_restored_older``: a snapshot of the store is saved (``SAVE``), more frames are
  committed, then the store is SIGKILLed and comes back from that snapshot (redis-server
  reads its ``dump.rdb`` on start): every session's copy in the store is older than the
  replicas' own;
- ``replica_sigstop``: the replica holding the second session is SIGSTOPped for
  ``--stop-s`` (75 s), then SIGCONTed (by then the fleet has replaced it);
- ``races``: ``--races`` times, two clients send the same frame of a session at once;
- ``scale``: ``resworld fleet scale`` out by one, then back in;
- ``fleet_stop``: SIGTERM to the fleet while requests are in flight (the drain must
  answer them).

Afterwards an undisturbed single server (``resworld serve``, same model) is sent every
session's frames in the same order, and each plan the fleet gave is compared with its
(prior and final waypoints, ``--tolerance-m``). One row per case: replies, non-200 by
status, 5xx, connection errors, frames lost, plans off, and the time to resume (from the
fault until every session has had a 200 again).
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import shlex
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

SECTION = "## Chaos"


def scrub_paths(text: str) -> str:
    """``text`` with the directories of absolute paths left out (the page and its JSON name no machine's paths)."""
    import re

    return re.sub(r"(?<![\w:/.])/(?:[\w.+-]+/)+", "", text)


def plan_distance_m(fleet: dict[str, Any], reference: dict[str, Any]) -> float:
    """Largest distance (m, per coordinate) between two results' prior and final waypoints."""
    return max(
        float(np.max(np.abs(np.asarray(fleet[key], dtype=np.float64) - np.asarray(reference[key], dtype=np.float64))))
        for key in ("prior_waypoints", "final_waypoints")
    )


@dataclass(frozen=True)
class ChaosConfig:
    """One run. Times in seconds."""

    model_dir: Path = Path("artifacts/tiny")
    cases: tuple[str, ...] = ()  # () = every case of CASES, in order
    replicas: int = 3
    sessions: int = 6
    interval_s: float = 0.5  # between one session's frames (the frames are 2 Hz keyframes)
    races: int = 20
    stop_s: float = 75.0  # how long replica_sigstop keeps its replica stopped
    settle_s: float = 3.0  # streaming after a case has healed, before the next
    commit_s: float = 3.0  # store_restored_older: streaming between the snapshot and the restore
    frame_deadline_s: float = 120.0  # a frame without a 200 by then is lost
    heal_timeout_s: float = 180.0  # how long a case waits for the fleet to heal
    tolerance_m: float = 1e-4
    scene_frames: int = 20

    def __post_init__(self) -> None:
        unknown = [c for c in self.cases if c not in CASES]
        if unknown:
            raise ValueError(f"cases: unknown {unknown}; choose from {', '.join(CASES)}")
        if self.replicas < 2 or self.sessions < 1 or self.races < 0 or self.scene_frames < 2:
            raise ValueError("replicas must be >= 2 (a case kills one), sessions >= 1, races >= 0, scene_frames >= 2")
        for name in ("interval_s", "stop_s", "settle_s", "commit_s", "frame_deadline_s", "heal_timeout_s", "tolerance_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0")


@dataclass
class Attempt:
    """One HTTP request of a session: what was sent, when, and what came back (never raises: failures are recorded)."""

    session: str
    frame: int
    case: str
    sent: float
    done: float = 0.0
    status: int | None = None  # None: no reply (refused, reset, timed out)
    error: str | None = None
    replica: str | None = None
    result: dict[str, Any] | None = None


@dataclass
class CaseRow:
    case: str
    replies: int
    non_200: dict[str, int]
    errors_5xx: int
    conn_errors: int
    frames_lost: int
    plans_off: int
    resume_s: float | None
    note: str = ""
    first_error: str | None = None  # the first non-200 body or connection error, for the JSON


class ChaosRun:
    """The fleet, the streaming sessions and the record of every request.

    Args:
        cfg: the run.
        workdir: state file, fleet log.
        log: progress lines.
    """

    def __init__(self, cfg: ChaosConfig, workdir: Path, log: Callable[[str], None] = print):
        self.cfg, self.workdir, self.log = cfg, Path(workdir), log
        self.state_file = self.workdir / "fleet.json"
        self.sessions = [f"chaos-{i}" for i in range(cfg.sessions)]
        self.case = "start"
        self.attempts: list[Attempt] = []
        self.notes: dict[str, str] = {}
        self.faults: dict[str, float] = {}
        self._lock = threading.Lock()
        self._stop_sending = threading.Event()
        self._inflight = 0
        self._threads: list[threading.Thread] = []
        self.frames = self._frames()
        self.proc: subprocess.Popen | None = None
        self._fleet_log = open(self.workdir / "fleet.log", "w")

    # ------------------------------------------------------------- frames

    def _frames(self) -> list[dict[str, Any]]:
        from clients.sdk import frame_from_world
        from resworld_data.world import RenderConfig, Scene

        info = json.loads((self.cfg.model_dir / "manifest.json").read_text())
        render = RenderConfig(height=int(info["image_height"]), width=int(info["image_width"]))
        scene = Scene.generate(seed=0, duration_s=0.5 * self.cfg.scene_frames + 1.0)
        frames = list(itertools.islice(scene.frames(rate="keyframe", render=render), self.cfg.scene_frames))
        return [json.loads(frame_from_world(f, session_id="chaos").model_dump_json()) for f in frames]  # a plan frame; its id is set per send

    def frame(self, session: str, k: int) -> dict[str, Any]:
        """Frame ``k`` of a session: the scene's frames over and over, time going on (each start over is a pose jump)."""
        n = len(self.frames)
        f = self.frames[k % n]
        span = self.frames[-1]["timestamp"] - self.frames[0]["timestamp"] + 0.5
        return dict(f, timestamp=f["timestamp"] + span * (k // n), session_id=session)

    # ------------------------------------------------------------- the fleet

    def start(self) -> None:
        from resworld_fleet.process import ROOT, die_with_parent, free_port

        self.port = free_port()
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
        env.setdefault("RESWORLD_INTRA_OP_THREADS", "1")
        env.setdefault("RESWORLD_DECODE_THREADS", "1")
        cmd = [sys.executable, "-m", "resworld_cli", "fleet", "--model-dir", str(self.cfg.model_dir), "--replicas", str(self.cfg.replicas),
               "--port", str(self.port), "--state-file", str(self.state_file)]  # fmt: skip
        self.proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=self._fleet_log, stderr=subprocess.STDOUT, preexec_fn=die_with_parent(signal.SIGTERM))
        self.wait_for(lambda: self.state() is not None, "the fleet's state file", self.cfg.heal_timeout_s)
        self.router = self.state()["router"]["url"]
        self.log(f"fleet: {self.cfg.replicas} replicas behind {self.router}")

    def state(self) -> dict[str, Any] | None:
        try:
            return json.loads(self.state_file.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return None

    def fleet_log(self) -> str:
        self._fleet_log.flush()
        return (self.workdir / "fleet.log").read_text(errors="replace")

    def wait_for(self, predicate: Callable[[], Any], what: str, timeout_s: float | None = None) -> Any:
        """Poll the fleet (another process) until ``predicate()`` is truthy; RuntimeError after the deadline or if it exits."""
        deadline = time.monotonic() + (timeout_s or self.cfg.heal_timeout_s)
        while True:
            value = predicate()
            if value:
                return value
            if self.proc is not None and self.proc.poll() is not None:
                raise RuntimeError(f"the fleet exited with {self.proc.returncode} while waiting for {what}: {self.fleet_log()[-3000:]}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"no {what} after {timeout_s or self.cfg.heal_timeout_s:g} s")
            time.sleep(0.1)

    def owner(self, session: str) -> str:
        """The replica that answered the session's latest 200."""
        with self._lock:
            return next(a.replica for a in reversed(self.attempts) if a.session == session and a.status == 200)

    def replica(self, replica_id: str) -> dict[str, Any]:
        return next(r for r in self.state()["replicas"] if r["id"] == replica_id)

    def serving(self, n: int | None = None) -> bool:
        """The fleet serves ``n`` (default: the configured count) replicas, none starting or down."""
        s = self.state()
        return bool(s) and len(s["replicas"]) == (n or self.cfg.replicas) and not (s.get("starting") or s.get("down"))

    def settle(self, seconds: float | None = None) -> None:
        """Let the sessions stream (the run's own pacing, not a wait for anything)."""
        self._stop_sending.wait(seconds or self.cfg.settle_s)

    def resumed(self) -> bool:
        """Every session has had a 200 that arrived after the current case's fault (or its start)."""
        since = self.faults.get(self.case, 0.0)
        with self._lock:
            return all(any(a.session == s and a.status == 200 and a.done >= since for a in self.attempts) for s in self.sessions)

    def fault(self) -> float:
        """Mark the moment the current case's fault happens (its resume time counts from here)."""
        now = time.monotonic()
        self.faults[self.case] = now
        return now

    # ------------------------------------------------------------- sessions

    def stream(self) -> None:
        """Start every session's thread; each sends its frames until ``stop_sending``."""
        for sid in self.sessions:
            t = threading.Thread(target=self._session, args=(sid,), name=f"chaos-{sid}", daemon=True)
            t.start()
            self._threads.append(t)
        self.wait_for(lambda: all(self._replied(sid) for sid in self.sessions), "a first reply for every session")

    def _replied(self, sid: str) -> bool:
        with self._lock:
            return any(a.session == sid and a.status == 200 for a in self.attempts)

    def post(self, client, session: str, k: int, body: dict[str, Any] | None = None) -> Attempt:
        """Send frame ``k`` of ``session`` once and record the attempt."""
        import httpx

        body = body or self.frame(session, k)
        attempt = Attempt(session, k, self.case, time.monotonic())
        with self._lock:
            self.attempts.append(attempt)
            self._inflight += 1
        try:
            r = client.post("/v1/plan", json={"frames": [body]}, headers={"X-Session-Id": session})
            attempt.status, attempt.replica = r.status_code, r.headers.get("x-replica-id")
            if r.status_code == 200:
                attempt.result = r.json()["results"][0]
            else:
                attempt.error = r.text[:200]
        except httpx.HTTPError as exc:
            attempt.error = f"{type(exc).__name__}: {exc}"
        finally:
            attempt.done = time.monotonic()
            with self._lock:
                self._inflight -= 1
        return attempt

    def _session(self, sid: str) -> None:
        import httpx

        with httpx.Client(base_url=self.router, timeout=self.cfg.frame_deadline_s) as client:
            for k in itertools.count():
                first = time.monotonic()
                while not self._stop_sending.is_set():
                    a = self.post(client, sid, k)
                    if a.status == 200 or time.monotonic() - first > self.cfg.frame_deadline_s:
                        break
                    self._stop_sending.wait(0.1)  # a failed frame goes again at once, bar a breath
                if self._stop_sending.wait(max(0.0, first + self.cfg.interval_s - time.monotonic())):
                    return

    def router_errors(self) -> str:
        """The tail of the router's error log (while the fleet runs: its directory goes with it)."""
        import re

        found = re.findall(r"config and logs in (\S+)\)", self.fleet_log())
        try:
            return (Path(found[-1]) / "logs" / "error.log").read_text(errors="replace")[-4000:] if found else ""
        except OSError:
            return ""

    def finish(self) -> None:
        """Stop the sessions and the fleet (SIGTERM) unless a case did."""
        self.router_log = self.router_errors() or getattr(self, "router_log", "")
        self._stop_sending.set()
        for t in self._threads:
            t.join(self.cfg.frame_deadline_s + 10)
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(120)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._fleet_log.close()

    # ------------------------------------------------------------- the reference

    def compare(self, compare: Callable[[dict, dict], float] = plan_distance_m) -> dict[tuple[str, int], float]:
        """Every frame with a 200 from the fleet, sent in order to an undisturbed server: (session, frame) -> distance, m."""
        import httpx

        from resworld_fleet.process import ServerProcess

        by_session: dict[str, dict[int, list[Attempt]]] = {}
        for a in self.attempts:
            if a.status == 200:
                by_session.setdefault(a.session, {}).setdefault(a.frame, []).append(a)
        settings = {"RESWORLD_INTRA_OP_THREADS": os.environ.get("RESWORLD_INTRA_OP_THREADS", "1"), "RESWORLD_DECODE_THREADS": "1"}
        out: dict[tuple[str, int], float] = {}

        def replay(url: str, session: str, frames: dict[int, list[Attempt]]) -> None:
            with httpx.Client(base_url=url, timeout=120) as client:
                for k in sorted(frames):
                    r = client.post("/v1/plan", json={"frames": [self.frame(session, k)]})
                    assert r.status_code == 200, f"the reference server refused {session} frame {k}: {r.text[:300]}"
                    want = r.json()["results"][0]
                    out[(session, k)] = max(compare(a.result, want) for a in frames[k])

        with ServerProcess(self.cfg.model_dir, settings) as server:
            threads = [threading.Thread(target=replay, args=(server.url, s, f)) for s, f in by_session.items()]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
        missing = sum(len(f) for f in by_session.values()) - len(out)
        assert missing == 0, f"{missing} frames were not compared (a replay failed)"
        return out

    # ------------------------------------------------------------- rows

    def rows(self, cases: list[str], distances: dict[tuple[str, int], float]) -> list[CaseRow]:
        return [tally(case, self.attempts, distances, self.cfg.tolerance_m, self.faults.get(case), self.notes.get(case, "")) for case in cases]


def tally(case: str, attempts: list[Attempt], distances: dict[tuple[str, int], float], tolerance_m: float,
          fault: float | None, note: str = "") -> CaseRow:  # fmt: skip
    """One case's row from the attempts sent while it ran.

    A frame belongs to the case in which it was first sent; it is lost when none of its
    attempts got a 200; it is off when its 200 differs from the reference by more than
    ``tolerance_m``. ``resume_s``: from the fault until every session that sent during
    the case has had a 200 that arrived after it.
    """
    mine = [a for a in attempts if a.case == case]
    statuses = Counter(a.status for a in mine if a.status is not None)
    first_case: dict[tuple[str, int], str] = {}
    ok: set[tuple[str, int]] = set()
    for a in attempts:
        first_case.setdefault((a.session, a.frame), a.case)
        if a.status == 200:
            ok.add((a.session, a.frame))
    frames = [key for key, c in first_case.items() if c == case]
    resume = None
    if fault is not None:
        sessions = {a.session for a in mine}
        firsts = [min((a.done for a in attempts if a.session == s and a.status == 200 and a.done >= fault), default=None) for s in sessions]
        resume = None if any(f is None for f in firsts) or not firsts else max(firsts) - fault
    return CaseRow(
        case=case,
        replies=sum(statuses.values()),
        non_200={str(s): n for s, n in sorted(statuses.items()) if s != 200},
        errors_5xx=sum(n for s, n in statuses.items() if s >= 500),
        conn_errors=sum(a.status is None for a in mine),
        frames_lost=sum(key not in ok for key in frames),
        plans_off=sum(distances.get(key, 0.0) > tolerance_m for key in frames if key in ok),
        resume_s=resume,
        note=note,
        first_error=next((f"{a.status or 'no reply'}: {a.error}" for a in mine if a.status != 200), None),
    )


# ----------------------------------------------------------------- the cases


def _kill(pid: int, sig: signal.Signals) -> None:
    try:
        os.kill(pid, sig)
    except ProcessLookupError:
        pass


def replica_sigkill(run: ChaosRun) -> None:
    victim = run.replica(run.owner(run.sessions[0]))
    run.fault()
    _kill(victim["pid"], signal.SIGKILL)
    run.wait_for(lambda: run.serving() and run.replica(victim["id"])["pid"] != victim["pid"], f"{victim['id']} back")
    run.notes[run.case] = f"{victim['id']} killed, restarted on its port"


def store_sigkill(run: ChaosRun) -> None:
    store = run.state()["store"]
    run.fault()
    _kill(store["pid"], signal.SIGKILL)
    run.wait_for(lambda: run.state()["store"]["pid"] != store["pid"], "the store back")
    run.notes[run.case] = "restarted empty; the replicas write their sessions back"


def _redis(url: str, *command: str) -> str:
    """One command to the store in RESP, its one-line reply (``+OK``, ``:12``) without the type byte."""
    host, port = url.split("://", 1)[1].split("/", 1)[0].rsplit(":", 1)
    with socket.create_connection((host, int(port)), timeout=30) as s:
        s.sendall((f"*{len(command)}\r\n" + "".join(f"${len(c)}\r\n{c}\r\n" for c in command)).encode())
        reply = s.recv(256).decode(errors="replace")
    if not reply or reply[0] == "-":
        raise RuntimeError(f"store {url}: {' '.join(command)} -> {reply.strip() or 'no reply'}")
    return reply[1:].strip()


def store_restored_older(run: ChaosRun) -> None:
    store = run.state()["store"]
    _redis(store["url"], "SAVE")  # dump.rdb in the store's directory, which its restart reads
    keys_then = _redis(store["url"], "DBSIZE")
    run.settle(run.cfg.commit_s)  # frames committed after the snapshot: the restored copy lacks them
    run.fault()
    _kill(store["pid"], signal.SIGKILL)
    run.wait_for(lambda: run.state()["store"]["pid"] != store["pid"], "the store back")
    keys_back = _redis(run.state()["store"]["url"], "DBSIZE")
    run.notes[run.case] = f"a snapshot of {keys_then} keys, restored after {run.cfg.commit_s:g} s more frames ({keys_back} keys on restart)"


def replica_sigstop(run: ChaosRun) -> None:
    victim = run.replica(run.owner(run.sessions[min(1, len(run.sessions) - 1)]))
    run.fault()
    _kill(victim["pid"], signal.SIGSTOP)
    run.settle(run.cfg.stop_s)
    _kill(victim["pid"], signal.SIGCONT)
    run.wait_for(lambda: run.serving() and run.replica(victim["id"])["pid"] != victim["pid"], f"{victim['id']} replaced")
    run.notes[run.case] = f"{victim['id']} stopped {run.cfg.stop_s:g} s; replaced after its missed liveness probes"


def races(run: ChaosRun) -> None:
    import httpx

    run.fault()
    same = 0
    with httpx.Client(base_url=run.router, timeout=run.cfg.frame_deadline_s) as a, httpx.Client(base_url=run.router, timeout=run.cfg.frame_deadline_s) as b:
        for k in range(run.cfg.races):
            session = f"chaos-race-{k % 2}"
            body = run.frame(session, k // 2)
            gate = threading.Barrier(2)
            got: list[Attempt] = []

            def send(client, got=got, gate=gate, body=body, session=session, k=k) -> None:
                gate.wait(30)
                got.append(run.post(client, session, k // 2, body))

            pair = [threading.Thread(target=send, args=(c,)) for c in (a, b)]
            for t in pair:
                t.start()
            for t in pair:
                t.join()
            if all(x.status == 200 for x in got) and plan_distance_m(got[0].result, got[1].result) == 0.0:
                same += 1
    run.notes[run.case] = f"{same}/{run.cfg.races} pairs answered with the same plan"


def scale(run: ChaosRun) -> None:
    from resworld_fleet.process import ROOT

    def to(n: int) -> float:
        start = time.monotonic()
        cmd = [sys.executable, "-m", "resworld_cli", "fleet", "scale", str(n), "--state-file", str(run.state_file)]
        done = subprocess.run(cmd, cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True, text=True, timeout=run.cfg.heal_timeout_s + 60)
        if done.returncode != 0:
            raise RuntimeError(f"resworld fleet scale {n}: {done.stderr}")
        return time.monotonic() - start

    run.fault()
    out = to(run.cfg.replicas + 1)
    run.settle()
    back = to(run.cfg.replicas)
    run.notes[run.case] = f"{run.cfg.replicas} -> {run.cfg.replicas + 1} in {out:.1f} s, back in {back:.1f} s"


def fleet_stop(run: ChaosRun) -> None:
    def busy() -> bool:
        with run._lock:
            return run._inflight > 0

    run.wait_for(busy, "a request in flight", 30)
    with run._lock:
        inflight = run._inflight
        run._stop_sending.set()  # no new frames; those in flight must be answered by the drain
    run.fault()
    run.router_log = run.router_errors()
    run.proc.send_signal(signal.SIGTERM)
    run.proc.wait(120)
    for t in run._threads:
        t.join(run.cfg.frame_deadline_s)
    run.notes[run.case] = f"SIGTERM with {inflight} request(s) in flight; fleet exited {run.proc.returncode}"


CASES: dict[str, Callable[[ChaosRun], None]] = {
    "replica_sigkill": replica_sigkill,
    "store_sigkill": store_sigkill,
    "store_restored_older": store_restored_older,
    "replica_sigstop": replica_sigstop,
    "races": races,
    "scale": scale,
    "fleet_stop": fleet_stop,
}


def run(cfg: ChaosConfig, log: Callable[[str], None] = print, compare: Callable[[dict, dict], float] = plan_distance_m,
        extra_cases: dict[str, Callable[[ChaosRun], None]] | None = None) -> dict[str, Any]:  # fmt: skip
    """Start the fleet, stream, run each case, stop, compare with the reference: the JSON document."""
    if not (cfg.model_dir / "manifest.json").is_file():
        raise FileNotFoundError(f"{cfg.model_dir / 'manifest.json'} not found: run `make export` first")
    table = {**CASES, **(extra_cases or {})}
    cases = list(cfg.cases or CASES) + list(extra_cases or {})
    started = datetime.now(timezone.utc).isoformat(timespec="seconds")
    t0 = time.monotonic()
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="resworld-chaos-") as tmp:
        chaos = ChaosRun(cfg, Path(tmp), log)
        try:
            chaos.start()
            chaos.stream()
            chaos.settle()
            for name in cases:
                chaos.case = name
                log(f"case {name} ...")
                start = time.monotonic()
                chaos.faults.setdefault(name, start)
                table[name](chaos)
                if chaos.proc.poll() is None:
                    chaos.wait_for(chaos.resumed, f"every session answered again after {name}")
                    chaos.settle()
                log(f"case {name}: {time.monotonic() - start:.1f} s; {chaos.notes.get(name, '')}")
            chaos.case = "end"
        finally:
            chaos.finish()
        fleet_log = (Path(tmp) / "fleet.log").read_text(errors="replace")
        router_log = chaos.router_log
    distances = chaos.compare(compare)
    rows = chaos.rows(cases, distances)
    for r in rows:
        log(f"{r.case}: {r.replies} replies, non-200 {r.non_200 or '-'}, 5xx {r.errors_5xx}, conn errors {r.conn_errors}, lost {r.frames_lost}, "
            f"off {r.plans_off}, resume {'-' if r.resume_s is None else f'{r.resume_s:.1f} s'}")  # fmt: skip
    return {
        "generated_at": started,
        "duration_s": time.monotonic() - t0,
        "config": {k: str(v) if isinstance(v, Path) else v for k, v in asdict(cfg).items()},
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "load_before": load_before, "load_after": os.getloadavg()},
        "frames_compared": len(distances),
        "max_distance_m": max(distances.values(), default=0.0),
        "rows": [asdict(r) for r in rows],
        "fleet_log_tail": scrub_paths(fleet_log[-4000:]),
        "router_error_log_tail": scrub_paths(router_log),
    }


# ----------------------------------------------------------------- report


def markdown_section(doc: dict[str, Any], command: str) -> str:
    """The "Chaos" section of docs/FLEET.md (from its heading to the end of the section)."""
    cfg = doc["config"]
    lines = [
        SECTION,
        "",
        f"Generated by `{command}` on {doc['generated_at']} ({doc['duration_s']:.0f} s; load average "
        f"{doc['machine']['load_before'][0]:.2f} before, {doc['machine']['load_after'][0]:.2f} after; {doc['machine']['cpus']} cores). "
        f"Method: `bench/chaos.py`. A `resworld fleet` of {cfg['replicas']} replicas; {cfg['sessions']} sessions stream 2 Hz frames "
        f"through its router for the whole run (one every {cfg['interval_s']:g} s, a frame without a 200 sent again); afterwards an "
        f"undisturbed `resworld serve` plans the same frames in the same order and every plan the fleet gave is compared with its "
        f"({doc['frames_compared']} frames, largest difference {doc['max_distance_m']:.1e} m; off means more than {cfg['tolerance_m']:g} m).",
        "",
        "| case | replies | non-200 by status | 5xx | connection errors | frames lost | plans off | time to resume, s | what happened |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in doc["rows"]:
        non = ", ".join(f"{s}: {n}" for s, n in r["non_200"].items()) or "-"
        resume = "-" if r["resume_s"] is None else f"{r['resume_s']:.1f}"
        lines.append(f"| {r['case']} | {r['replies']} | {non} | {r['errors_5xx']} | {r['conn_errors']} | {r['frames_lost']} | {r['plans_off']} | {resume} | {r['note']} |")
    lines += [
        "",
        "Time to resume: from the fault until every session that was streaming has had a 200 that arrived after it; a session",
        "on a healthy replica resumes within one frame interval. A frame counts in the case during which it was first sent.",
    ]
    return "\n".join(lines) + "\n"


def section_span(lines: list[str]) -> tuple[int, int] | None:
    """Where the page's "Chaos" section is: its first line and the line after it (the next ``## `` heading or the end)."""
    start = next((i for i, line in enumerate(lines) if line.rstrip("\n") == SECTION), None)
    if start is None:
        return None
    return start, next((i for i in range(start + 1, len(lines)) if lines[i].startswith("## ")), len(lines))


def write_section(path: Path, section: str) -> None:
    """Put ``section`` in place of the page's "Chaos" section (up to the next ``## `` heading), or at its end."""
    text = path.read_text() if path.is_file() else ""
    lines = text.splitlines(keepends=True)
    span = section_span(lines)
    if span is None:
        body = text.rstrip("\n")
        path.write_text((body + "\n\n" if body else "") + section)
        return
    rest = "".join(lines[span[1]:])
    path.write_text("".join(lines[: span[0]]) + section + ("\n" + rest if rest else ""))


def kept_section(path: Path) -> str:
    """The page's "Chaos" section as it stands ("" without one): what a rewrite of the rest of the page keeps."""
    lines = path.read_text().splitlines(keepends=True) if path.is_file() else []
    span = section_span(lines)
    return "" if span is None else "".join(lines[span[0] : span[1]])


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of ``resworld bench chaos`` (also ``python -m bench.chaos``)."""
    d = ChaosConfig()
    parser.add_argument("--model-dir", type=Path, default=d.model_dir, help="exported model (default %(default)s)")
    parser.add_argument("--cases", default=",".join(CASES), help="comma-separated, in order (default: all: %(default)s)")
    parser.add_argument("--replicas", type=int, default=d.replicas, help="(default %(default)s)")
    parser.add_argument("--sessions", type=int, default=d.sessions, help="streaming sessions (default %(default)s)")
    parser.add_argument("--races", type=int, default=d.races, help="same-frame races (default %(default)s)")
    parser.add_argument("--stop-s", type=float, default=d.stop_s, help="how long a replica stays SIGSTOPped (default %(default)s)")
    parser.add_argument("--markdown", type=Path, default=Path("docs/FLEET.md"), help="page whose Chaos section is written (default %(default)s)")
    parser.add_argument("--json", type=Path, default=Path("docs/chaos.json"), help="(default %(default)s)")


def command_line(args: argparse.Namespace) -> str:
    """The command that reproduces this run, every flag spelled out (the section's first line quotes it)."""
    parts = ["resworld", "bench", "chaos"]
    for name in ("model_dir", "cases", "replicas", "sessions", "races", "stop_s", "markdown", "json"):
        value = getattr(args, name)
        parts += ["--" + name.replace("_", "-"), f"{value:g}" if isinstance(value, float) else str(value)]
    return shlex.join(parts)


def run_command(args: argparse.Namespace) -> int:
    """``resworld bench chaos``: run, then write the JSON and the page's Chaos section; status 1 when a row is not all zeros."""
    try:
        cases = tuple(c.strip() for c in args.cases.split(",") if c.strip())
        cfg = ChaosConfig(model_dir=Path(args.model_dir), cases=cases, replicas=args.replicas, sessions=args.sessions,
                          races=args.races, stop_s=args.stop_s)  # fmt: skip
    except ValueError as exc:
        print(f"resworld bench chaos: {exc}", file=sys.stderr)
        return 2
    doc = run(cfg, log=lambda line: print(line, file=sys.stderr, flush=True))
    Path(args.json).write_text(json.dumps(doc, indent=2) + "\n")
    write_section(Path(args.markdown), markdown_section(doc, command_line(args)))
    print(f"wrote {args.json} and the Chaos section of {args.markdown}", file=sys.stderr)
    bad = [r["case"] for r in doc["rows"] if r["errors_5xx"] or r["frames_lost"] or r["plans_off"] or r["conn_errors"]]
    if bad:
        print(f"resworld bench chaos: not clean: {', '.join(bad)}", file=sys.stderr)
    return 1 if bad else 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="resworld bench chaos", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    return run_command(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
