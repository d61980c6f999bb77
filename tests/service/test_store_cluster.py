"""The history store on a Redis Cluster: the interface suite, one slot per session, a master killed mid-stream.

The cluster is real and local: six ``redis-server --cluster-enabled yes`` processes on
free loopback ports (three masters, three replicas, ``--cluster-node-timeout 1000``,
nothing persisted), joined by ``redis-cli --cluster create``; the tests fail, not skip,
when either program is missing. The interface tests of ``tests/service/test_store.py``
run here unchanged (imported, with this module's ``make_store`` handing out cluster
stores), so every implementation passes one suite. A killed master is started again
at the end of its test (it rejoins as the replica of the one promoted), so each test
starts from a whole cluster.
"""

from __future__ import annotations

import asyncio
import re
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from resworld_fleet.process import die_with_parent, free_port
from service.sessions import History
from service.store import RedisHistoryStore, StoreError, open_store, stored_frames
from tests.service.conftest import assert_matches_offline
from tests.service.test_store import L1, L2, grow, info, plan, run  # noqa: F401  (run: the one-event-loop fixture)
from tests.service.test_store import (  # noqa: F401  (collected here: the interface suite, against the cluster)
    test_commit_then_load_is_the_same_history,
    test_commits_are_checked_against_the_copy_read_and_a_stale_writer_loses,
    test_delete_leaves_a_tombstone_naming_the_newest_lineage,
    test_keys_carry_the_model_hash,
    test_racing_writers_commit_exactly_once,
    test_a_store_lists_its_sessions_up_to_a_limit,
    test_released_hot_copy_drops_only_an_unshared_store,
)

NODES = 6  # three masters, each with one replica
NODE_TIMEOUT_MS = 1000
READY_S = 30.0  # bound of every wait on the cluster (start, failover, rejoin)


def cluster_ports(n: int) -> list[int]:
    """``n`` free loopback ports whose cluster bus ports (port + 10000) are free too, all distinct."""
    taken: set[int] = set()
    ports = []
    while len(ports) < n:
        port = free_port()
        if port + 10000 >= 65536 or {port, port + 10000} & taken:
            continue
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port + 10000))
            except OSError:
                continue
        taken |= {port, port + 10000}
        ports.append(port)
    return ports


class Cluster:
    """Six ``redis-server`` in cluster mode on loopback: ``with Cluster(tmp) as c: c.url``."""

    def __init__(self, workdir: Path):
        from resworld_fleet.router import find_program

        self.server = find_program("redis-server", "redis-server")
        self.cli_binary = find_program("redis-cli", "redis-tools")
        self.workdir = workdir
        self.ports = cluster_ports(NODES)
        self.processes: dict[int, subprocess.Popen] = {}
        self.killed: set[int] = set()  # nodes down on purpose
        self.url = "redis+cluster://" + ",".join(f"127.0.0.1:{p}" for p in self.ports[:2])

    def __enter__(self) -> Cluster:
        try:
            for port in self.ports:
                self.start(port)
            nodes = [f"127.0.0.1:{p}" for p in self.ports]
            self.cli(self.ports[0], "--cluster", "create", *nodes, "--cluster-replicas", "1", "--cluster-yes")
            self.wait_whole()
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc) -> None:
        for process in self.processes.values():
            if process.poll() is None:
                process.kill()
            process.wait(10)

    def start(self, port: int) -> None:
        """Start (or start again: same config file, so it rejoins) the node on ``port``; returns once it answers."""
        node = self.workdir / str(port)
        node.mkdir(exist_ok=True)
        args = [
            self.server, "--port", str(port), "--bind", "127.0.0.1", "--cluster-enabled", "yes",
            "--cluster-config-file", "nodes.conf", "--cluster-node-timeout", str(NODE_TIMEOUT_MS),
            "--appendonly", "no", "--save", "", "--dir", str(node), "--logfile", "redis.log",
        ]  # fmt: skip
        self.killed.discard(port)
        self.processes[port] = subprocess.Popen(
            args, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT, preexec_fn=die_with_parent()
        )
        self.poll(lambda: self.cli(port, "PING") == "PONG", f"node {port} answers PING")

    def kill(self, port: int) -> None:
        self.killed.add(port)
        self.processes[port].send_signal(signal.SIGKILL)
        self.processes[port].wait(10)

    def cli(self, port: int, *args: str) -> str:
        done = subprocess.run([self.cli_binary, "-p", str(port), *args], capture_output=True, text=True, timeout=10)
        return done.stdout.strip()

    def info(self, port: int, section: str) -> dict[str, str]:
        lines = self.cli(port, "INFO", section).splitlines()
        return dict(line.split(":", 1) for line in lines if ":" in line and not line.startswith("#"))

    def alive(self) -> list[int]:
        return [p for p, process in self.processes.items() if process.poll() is None]

    def master_of(self, key: str) -> int:
        """The port of the master that serves ``key``'s slot now."""
        slot = int(self.cli(self.alive()[0], "CLUSTER", "KEYSLOT", key))
        for line in self.cli(self.alive()[0], "CLUSTER", "NODES").splitlines():
            fields = line.split()
            if "master" in fields[2] and "fail" not in fields[2]:
                for r in fields[8:]:
                    lo, _, hi = r.partition("-")
                    if int(lo) <= slot <= int(hi or lo):
                        return int(fields[1].split(":")[1].split("@")[0])
        raise AssertionError(f"no master serves slot {slot}")

    def replica_of(self, master: int) -> int:
        info = self.info(master, "replication")
        return int(info["slave0"].split("port=")[1].split(",")[0])

    def wait_whole(self) -> None:
        """Every node sees the cluster ok, and every master has a replica that is in sync."""

        def whole() -> bool:
            if any("cluster_state:ok" not in self.cli(p, "CLUSTER", "INFO") for p in self.alive()):
                return False
            roles = [self.info(p, "replication") for p in self.alive()]
            masters = [r for r in roles if r.get("role") == "master"]
            replicas = [r for r in roles if r.get("role") == "slave"]
            return len(masters) == 3 and len(replicas) == 3 and all(r.get("master_link_status") == "up" for r in replicas)

        self.poll(whole, "the cluster is ok with three masters and three replicas in sync")

    def poll(self, condition, what: str) -> None:
        deadline = time.monotonic() + READY_S
        while not condition():
            dead = [p for p, process in self.processes.items() if process.poll() is not None and p not in self.killed]
            assert not dead, f"cluster nodes {dead} exited"
            assert time.monotonic() < deadline, f"not within {READY_S:g} s: {what}"
            time.sleep(0.05)

    def flush(self) -> None:
        for port in self.alive():
            if self.info(port, "replication").get("role") == "master":
                self.cli(port, "FLUSHALL")


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    from resworld_fleet.router import MissingProgram

    try:
        made = Cluster(tmp_path_factory.mktemp("cluster"))
    except MissingProgram as exc:
        pytest.fail(str(exc))
    with made:
        yield made


@pytest.fixture
def make_store(cluster):
    """Cluster stores for the imported interface suite (its ``make_store`` gives local and single-server ones)."""
    opened = []

    def make(model_hash: str = "m1") -> RedisHistoryStore:
        store = open_store(cluster.url, model_hash, 60, 0.5)
        opened.append(store)
        return store

    yield make
    for store in opened:
        asyncio.run(store.close())
    cluster.flush()


def meta_key(model_hash: str, session_id: str) -> str:
    return f"resworld:{model_hash}:{{{session_id}}}:meta"


def lag_replica(cluster: Cluster, master: int, session_id: str) -> int:
    """Freeze ``master``'s replica and fill its replication link (32 MiB into the session's slot), so
    that what the master takes next never reaches the replica before the master dies; returns its port.
    (Replication is asynchronous: a master that dies takes its last writes with it.)"""
    import redis

    replica = cluster.replica_of(master)
    assert cluster.cli(master, "WAIT", "1", "5000") == "1", "the replica is not in sync before the test"
    cluster.processes[replica].send_signal(signal.SIGSTOP)
    direct = redis.Redis(port=master, socket_timeout=10)
    for _ in range(4):
        direct.set(f"filler:{{{session_id}}}", b"x" * (8 << 20))
    direct.close()
    return replica


def kill_and_promote(cluster: Cluster, master: int, replica: int) -> None:
    """SIGKILL ``master``, let its frozen replica go on, and wait until the cluster has promoted it."""
    cluster.kill(master)
    cluster.processes[replica].send_signal(signal.SIGCONT)
    cluster.poll(lambda: cluster.info(replica, "replication").get("role") == "master", f"replica {replica} promoted")
    cluster.poll(lambda: "cluster_state:ok" in cluster.cli(replica, "CLUSTER", "INFO"), "the cluster ok again")


def stored_version(cluster: Cluster, port: int, key: str) -> int:
    """The version the node on ``port`` holds for a session (0: none), read on that node alone."""
    return int(cluster.cli(port, "HGET", key, "version") or 0)


def stored_info(client, session_id: str) -> dict | None:
    """``GET /v1/sessions/{id}`` of a replica without a hot copy: the store's answer, None while it has none
    (or while that replica's store is degraded: its sweeper may have met the outage too)."""
    r = client.get(f"/v1/sessions/{session_id}", params={"digest": "true"})
    return r.json() if r.status_code == 200 else None


def in_thread(fn, *args) -> threading.Thread:
    thread = threading.Thread(target=fn, args=args, daemon=True)
    thread.start()
    return thread


def heal(cluster: Cluster, port: int) -> None:
    """Start the killed node again (it rejoins as the promoted one's replica) and wait for the whole cluster."""
    cluster.start(port)
    cluster.wait_whole()
    cluster.flush()


# --------------------------------------------------------------------------- the cluster's own


def test_a_sessions_keys_share_one_slot_and_sessions_spread_over_the_masters(cluster, run):
    store = open_store(cluster.url, "slots", 30, 0.5)
    h1 = grow(History(), [0.0, 0.5, 1.0, 1.5])
    h2 = grow(h1, [2.0, 2.5])
    run(store.commit("s", None, History(), h1, L1))
    run(store.commit("s", L1, h1, h2, L2))
    key = meta_key("slots", "s")
    slot = cluster.cli(cluster.ports[0], "CLUSTER", "KEYSLOT", key)
    owner = cluster.master_of(key)
    keys = cluster.cli(owner, "CLUSTER", "GETKEYSINSLOT", slot, "100").split()
    assert len(keys) == 1 + len(h2.entries) and key in keys  # the meta hash and one key per cached frame, no leftovers
    for k in keys + [key.replace(":meta", ":deleted")]:
        assert cluster.cli(owner, "CLUSTER", "KEYSLOT", k) == slot, k
    for k in keys:
        assert 0 < int(cluster.cli(owner, "PTTL", k)) <= 30_000
    run(store.delete("s"))
    assert cluster.cli(owner, "CLUSTER", "GETKEYSINSLOT", slot, "100").split() == [key.replace(":meta", ":deleted")]
    # sessions, not keys, are what the cluster spreads: a dozen land on all three masters
    assert len({cluster.master_of(meta_key("slots", f"car-{i}")) for i in range(12)}) == 3
    run(store.close())
    cluster.flush()


def test_the_epoch_is_one_key_every_replica_reads_alike(cluster, run):
    a, b = open_store(cluster.url, "epoch", 30, 0.5), open_store(cluster.url, "epoch", 30, 0.5)
    first = run(a.epoch())
    assert run(b.epoch()) == first == run(a.epoch())
    cluster.flush()  # the cluster emptied: a new epoch, which every replica sees
    assert run(b.epoch()) != first and run(a.epoch()) == run(b.epoch())
    for store in (a, b):
        run(store.close())


@pytest.mark.parametrize(
    ("url", "problem"),
    [
        ("redis+cluster://127.0.0.1", "host:port"),
        ("redis+cluster://127.0.0.1:7000,,127.0.0.1:7001", "host:port"),
        ("redis+cluster://127.0.0.1:port", "TCP port"),
        ("redis+cluster://127.0.0.1:70000", "TCP port"),
        ("redis+cluster://127.0.0.1:7000/2", "one database"),
        ("redis+cluster://127.0.0.1:7000?ssl=1", "no query"),
        ("memcached://127.0.0.1:11211", "redis+cluster://"),
    ],
)
def test_a_bad_store_url_is_refused_naming_what_is_wrong(url, problem):
    from pydantic import ValidationError

    from service.settings import Settings

    with pytest.raises(ValueError, match=re.escape(problem)):
        open_store(url, "m", 60, 0.5)
    with pytest.raises(ValidationError, match=re.escape(problem)):
        Settings(model_dir=Path("."), store_url=url)


def test_cluster_urls_name_their_startup_nodes_and_a_dead_cluster_is_a_store_error(run):
    from service.settings import Settings

    url = "valkeys+cluster://user:p%40ss@10.0.0.5:7000,[::1]:7001/0"
    assert Settings(model_dir=Path("."), store_url=url).store_url == url
    store = open_store(url, "m", 60, 0.5)
    assert store.cluster.nodes == (("10.0.0.5", 7000), ("::1", 7001))
    assert (store.cluster.tls, store.cluster.username, store.cluster.password) == (True, "user", "p@ss")
    dead = open_store(f"redis+cluster://127.0.0.1:{free_port()}", "m", 60, 0.2)  # nothing there: made all the same
    start = time.monotonic()
    with pytest.raises(StoreError):
        run(dead.head("s"))
    with pytest.raises(StoreError):
        run(dead.commit("s", None, History(), grow(History(), [0.0]), L1))
    assert time.monotonic() - start < 5.0  # no hang


# --------------------------------------------------------------------------- a master killed mid-stream


def test_a_master_killed_mid_stream_loses_no_commit_and_never_rolls_back(cluster, run):
    """The connector alone: a writer commits frames of one session; its master dies with the last
    commits not yet on its replica. Commits fail while the slot has no master (StoreError: the
    writer degrades), succeed again once the replica is promoted, and the promoted replica's older
    copy is repaired by the conflict policy, never adopted."""
    from service.metrics import Metrics
    from service.replication import connect
    from service.sessions import SessionState, SessionStore

    store = open_store(cluster.url, "failover", 60, 0.5)
    sessions = SessionStore(10, ttl_s=600)
    replication = connect(store, sessions, Metrics(2), retry_max_s=1.0, retry_after_s=1)
    s = SessionState("mid-stream", 0.0, 0.0)
    key = meta_key("failover", "mid-stream")
    labels, sources = [], []

    async def step(t: float) -> str:
        sources.append(await replication.sync(s))
        new = grow(s.history, [t])
        stamp, label = await replication.write(s, new)
        sessions.replace(s, new, stamp)
        labels.append(label)
        return label

    master = cluster.master_of(key)
    for i in range(5):
        assert run(step(0.5 * i)) == "written"
    replica = lag_replica(cluster, master, "mid-stream")
    for i in range(5, 8):
        assert run(step(0.5 * i)) == "written"  # on the master only
    assert stored_version(cluster, master, key) == 8

    async def commit_while_it_dies() -> None:
        killing = asyncio.create_task(asyncio.to_thread(kill_and_promote, cluster, master, replica))
        await step(4.0)  # in flight while the master dies: written or degraded, never half of it
        await killing

    run(commit_while_it_dies())
    assert stored_version(cluster, replica, key) == 5 < s.version  # older than the writer's: the lagging commits were lost

    t, deadline, after = 4.5, time.monotonic() + READY_S, 0
    while after < 3:  # frames go on (a 20 Hz client) until three more commits landed on the promoted master
        assert time.monotonic() < deadline, f"commits never succeeded again after the failover: {labels}"
        after = after + 1 if run(step(t)) == "written" else 0
        t += 0.5
        if after == 0:
            time.sleep(0.05)
    assert "degraded" in labels  # the outage was seen (StoreError), and served from memory meanwhile
    assert "store" not in sources  # the older copy was never adopted
    stored = run(store.load("mid-stream"))
    assert stored.stamp == s.stamp and stored.history.digest() == s.history.digest()
    assert stored.history.frames_seen == s.history.frames_seen == len(labels)  # every frame counted, none lost
    # no half-applied commit: every key of the slot is the metadata, a frame it lists, or a blob of a commit
    # that never ran (unlisted, with the session TTL, so it goes by itself)
    slot = cluster.cli(replica, "CLUSTER", "KEYSLOT", key)
    listed = {k for _, k in stored_frames({"frames": cluster.cli(replica, "HGET", key, "frames")})}
    for k in cluster.cli(replica, "CLUSTER", "GETKEYSINSLOT", slot, "1000").split():
        assert k == key or k in listed or k.startswith("filler") or 0 < int(cluster.cli(replica, "PTTL", k)) <= 60_000, k
    run(store.close())
    heal(cluster, master)


def test_a_stream_through_the_service_survives_a_master_killed_mid_stream(cluster, warp_model, warp_references, client_factory):
    """Two apps on the cluster; replica A serves a stream, its session's master dies mid-stream with
    commits not yet replicated. Every reply is 200 and each plan equals the undisturbed run of the
    same frames (and the offline model) to 1e-4 m; replica B then finds the whole session."""
    ref = warp_references["12hz"]
    a = client_factory(warp_model.model_dir, max_batch_size=2, store_url=cluster.url)
    b = client_factory(warp_model.model_dir, max_batch_size=2, store_url=cluster.url)
    calm = [plan(a, f, warp_model.cameras, "calm") for f in ref.frames]
    master = cluster.master_of(meta_key(warp_model.manifest.model_hash, "storm"))
    stormy, replica, killer = [], 0, None
    for i, f in enumerate(ref.frames):
        if i == 5:
            replica = lag_replica(cluster, master, "storm")
        if i == 8:  # the master dies while this frame is planned and committed
            killer = in_thread(kill_and_promote, cluster, master, replica)
        stormy.append(plan(a, f, warp_model.cameras, "storm"))
        if i == 8:
            killer.join(READY_S)
            assert not killer.is_alive()
    for i, (quiet, result) in enumerate(zip(calm, stormy)):
        assert result["history"]["reset"] == (i == 0) and result["history"]["source"] != "store"
        for field in ("prior_waypoints", "final_waypoints"):
            np.testing.assert_allclose(result[field], quiet[field], atol=1e-4, rtol=0)
        for mode, plans in result["modes"].items():
            np.testing.assert_allclose(plans["final_waypoints"], quiet["modes"][mode]["final_waypoints"], atol=1e-4, rtol=0)
        if i in ref.compare:
            assert_matches_offline(result, ref, i)
    assert "degraded" in {r["history"]["store"] for r in stormy[8:]}
    deadline = time.monotonic() + READY_S  # A's sweeper writes the session back to the promoted master
    while (theirs := stored_info(b, "storm")) is None or theirs["version"] != len(ref.frames):
        assert time.monotonic() < deadline, f"the session never reached the promoted master: {theirs}"
        time.sleep(0.05)
    mine = info(a, "storm")
    assert theirs["source"] == "store" and theirs["digest"] == mine["digest"] and theirs["frames_seen"] == len(ref.frames)
    heal(cluster, master)


def test_the_cluster_lists_the_sessions_of_every_master(make_store, run):
    """SCAN goes to every master: sessions whose slots three different masters own are all listed."""
    store = make_store()
    ids = [f"listed-{i}" for i in range(24)]  # 24 hash tags spread over the three masters' slot ranges
    for sid in ids:
        run(store.commit(sid, None, History(), grow(History(), [0.0]), L1))
    listed, more = run(store.sessions(100))
    assert not more and sorted(s.session_id for s in listed) == sorted(ids)
