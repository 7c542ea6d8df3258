"""Faults, each on real servers on loopback: a reload to a corrupt bundle under load, three
good reloads under load (and, in-process, a replaced bundle freed without a collection), the
served bundle directory removed or replaced on disk, a build that runs out of disk space,
idle connections and a slow-body client, a killed worker of `--workers 2`.
Every load is bounded in requests and stops by itself; nothing asserts on speed."""

from __future__ import annotations

import errno
import gc
import json
import os
import shutil
import signal
import socket
import threading
import time
import weakref
from pathlib import Path
from typing import Self

import httpx
import numpy as np
import pytest

pytest.register_assert_rewrite("server_fixtures")
from server_fixtures import ADMIN, SECRET, run_server

from phasematch.motion import read_bvh
from phasematch.wire import MEDIA_TYPE, encode_match

pytest_plugins = ["server_fixtures"]  # server_bundles, server_logs, server

AUTH = {"Authorization": f"Bearer {ADMIN}"}
WAIT_S = 120.0  # bound of every wait; never asserted on as a speed


def bundle_hash(path: Path) -> str:
    return json.loads((Path(path) / "manifest.json").read_text())["bundle_hash"]


@pytest.fixture(scope="module")
def body(server_bundles) -> bytes:
    """One binary match request: a second of a biped run."""
    files = sorted(Path(server_bundles["biped"]).glob("*_run-*.bvh")) or sorted(
        Path(server_bundles["biped"]).glob("*.bvh"))
    positions = read_bvh(files[0]).global_positions()[30:61].astype(np.float32)
    return encode_match({"character": "biped", "database": "quad", "fps": 30.0}, positions)


class Load:
    """`threads` clients posting `body` until stopped (at most `limit` requests each);
    every answer's (status, bundle) or the exception's name, in order per thread."""

    def __init__(self, url: str, body: bytes, threads: int = 2, limit: int = 3000,
                 new_connections: bool = False):
        self.url, self.body, self.limit, self.new = url, body, limit, new_connections
        self.seen: list[list[tuple]] = [[] for _ in range(threads)]
        self.stop = threading.Event()
        self.threads = [threading.Thread(target=self._run, args=(i,)) for i in range(threads)]

    def _run(self, i: int) -> None:
        with httpx.Client(base_url=self.url, timeout=60.0) as client:
            for _ in range(self.limit):
                if self.stop.is_set():
                    return
                try:
                    post = httpx.post if self.new else client.post
                    r = post(self.url + "/v1/match" if self.new else "/v1/match",
                             content=self.body, headers={"content-type": MEDIA_TYPE}, timeout=60.0)
                    self.seen[i].append((r.status_code, r.json().get("bundle")))
                except (httpx.HTTPError, ValueError) as exc:
                    self.seen[i].append((type(exc).__name__, None))

    @property
    def count(self) -> int:
        return sum(map(len, self.seen))

    def answers(self) -> list[tuple]:
        return [a for s in self.seen for a in s]

    def wait_for(self, more: int) -> None:
        """Until `more` further answers arrived (bounded)."""
        goal, deadline = self.count + more, time.monotonic() + WAIT_S
        while self.count < goal:
            assert time.monotonic() < deadline, f"the load gave {self.count}, not {goal}"
            assert any(t.is_alive() for t in self.threads), "the load stopped"
            time.sleep(0.02)

    def __enter__(self) -> Self:
        for t in self.threads:
            t.start()
        self.wait_for(10)
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        for t in self.threads:
            t.join(timeout=WAIT_S)


def assert_refused(r: httpx.Response, status: int, code: str) -> str:
    assert r.status_code == status, r.text
    assert r.json()["error"] == code, r.text
    return r.json()["detail"]


# ------------------------------------------------------------------ corrupt bundles


def corrupt_copies(bundle: Path, root: Path) -> dict[str, Path]:
    """Copies of `bundle`, each damaged one way."""
    out = {}
    manifest = json.loads((bundle / "manifest.json").read_text())
    files = sorted(manifest["files"], key=lambda f: -manifest["files"][f]["size"])
    for kind in ("flipped byte", "truncated file", "missing file", "manifest not JSON"):
        copy = root / kind.replace(" ", "-")
        shutil.copytree(bundle, copy)
        victim = copy / files[0]
        if kind == "flipped byte":
            data = bytearray(victim.read_bytes())
            data[len(data) // 2] ^= 0xFF
            victim.write_bytes(bytes(data))
        elif kind == "truncated file":
            victim.write_bytes(victim.read_bytes()[: manifest["files"][files[0]]["size"] // 2])
        elif kind == "missing file":
            victim.unlink()
        else:
            (copy / "manifest.json").write_text('{"format": ')
        out[kind] = copy
    return out


def test_a_reload_to_a_corrupt_bundle_under_load_is_refused_and_fails_no_request(
        server_bundles, server_logs, body, tmp_path):
    bundle = Path(server_bundles["bundle"])
    old = bundle_hash(bundle)
    bad = corrupt_copies(bundle, tmp_path)
    with run_server(bundle, server_logs) as s, s.client() as admin, Load(s.url, body) as load:
        for kind, path in bad.items():
            r = admin.post("/v1/admin/reload", headers=AUTH, json={"bundle": str(path)})
            detail = assert_refused(r, 409, "bundle_refused")
            assert str(path) in detail, (kind, detail)
            load.wait_for(5)  # still answering, from the old bundle
            assert admin.get("/readyz").json()["bundle"] == old
        metrics = admin.get("/metrics").text
    answers = load.answers()
    assert answers and all(a == (200, old) for a in answers), [a for a in answers if a != (200, old)][:5]
    assert f'phasematch_reloads_total{{outcome="refused"}} {float(len(bad))}' in metrics


# ------------------------------------------------------------------ good reloads


def test_three_good_reloads_under_an_8_connection_load_fail_no_request(
        server_bundles, server_logs, body):
    """To bundle2, back and to bundle2 again while 8 clients post: every request answered,
    by one bundle or the other, and no replaced bundle left for a full collection (the
    server's warning). benchmarks/bench_reload.py measures the pause."""
    first, second = Path(server_bundles["bundle"]), Path(server_bundles["bundle2"])
    hashes = {bundle_hash(first), bundle_hash(second)}
    with run_server(first, server_logs) as s, s.client() as admin, Load(s.url, body, threads=8) as load:
        for target in (second, first, second):
            r = admin.post("/v1/admin/reload", headers=AUTH, json={"bundle": str(target)})
            assert r.status_code == 200 and r.json()["bundle"] == bundle_hash(target), r.text
            load.wait_for(40)
        metrics = admin.get("/metrics").text
    answers = load.answers()
    assert all(status == 200 and bundle in hashes for status, bundle in answers), \
        [a for a in answers if a[0] != 200 or a[1] not in hashes][:5]
    assert all(seen[-1] == (200, bundle_hash(second)) for seen in load.seen)
    assert 'phasematch_reloads_total{outcome="ok"} 3.0' in metrics
    assert "still in memory" not in s.log.read_text()


def test_a_replaced_bundle_is_freed_without_a_collection(server_bundles, body):
    """A reload collects only what is not frozen (server.state.install): a replaced bundle,
    frozen with the rest, must be freed by reference counting, so must hold no cycle."""
    from phasematch.server.metrics import Metrics
    from phasematch.server.routes.match import parse
    from phasematch.server.service import match_batch
    from phasematch.server.settings import Settings
    from phasematch.server.state import ServerState

    state = ServerState(Settings(bundle=server_bundles["bundle"], secret=SECRET), Metrics())
    try:
        state.start()
        answers = match_batch(state, [parse(state, MEDIA_TYPE, body)] * 3)  # its caches filled
        assert all(isinstance(a, dict) for a in answers), answers
        replaced = weakref.ref(state.current)
        del answers
        state.reload(server_bundles["bundle2"])
        assert replaced() is None, [type(r).__name__ for r in gc.get_referrers(replaced())]
    finally:
        state.close()
        gc.unfreeze()  # the rest of the test session collects as usual


# ------------------------------------------------------------------ the bundle on disk


def test_the_served_bundle_removed_or_replaced_on_disk_keeps_serving_and_readyz_says_so(
        server_bundles, server_logs, body, tmp_path):
    current = tmp_path / "current"
    shutil.copytree(server_bundles["bundle"], current)
    old, new = bundle_hash(current), bundle_hash(server_bundles["bundle2"])
    with run_server(current, server_logs) as s, s.client() as c:
        ready = c.get("/readyz").json()
        assert (ready["disk"], ready["bundle"]) == ("as loaded", old)
        with Load(s.url, body) as load:
            shutil.rmtree(current)
            load.wait_for(20)  # answered from what was loaded (open and mapped files)
            ready = c.get("/readyz")
            assert ready.status_code == 200, ready.text  # still ready: it answers correctly
            assert ready.json()["disk"] == "removed" and str(current) in ready.json()["detail"]
            assert_refused(c.post("/v1/admin/reload", headers=AUTH), 409, "bundle_refused")
            load.wait_for(10)
            # another bundle published at the path
            shutil.copytree(server_bundles["bundle2"], current)
            ready = c.get("/readyz").json()
            assert ready["disk"] == "replaced" and new[:12] in ready["detail"]
            assert ready["bundle"] == old
            r = c.post("/v1/admin/reload", headers=AUTH)  # the path it serves, re-read
            assert r.status_code == 200 and r.json()["bundle"] == new, r.text
            load.wait_for(10)
        ready = c.get("/readyz").json()
        assert (ready["disk"], ready["bundle"]) == ("as loaded", new)
    answers = load.answers()
    assert all(status == 200 for status, _ in answers), [a for a in answers if a[0] != 200][:5]
    assert answers[-1] == (200, new)


# ------------------------------------------------------------------ a full disk


@pytest.mark.parametrize("writer", ["save_array", "write_manifest"])
def test_a_build_that_runs_out_of_disk_space_leaves_the_old_bundle_and_says_so(
        server_bundles, tmp_path, monkeypatch, capsys, writer):
    """The disk fills up while the bundle is written (early: an array; late: the
    manifest): one clear line, exit status 2, the published bundle untouched, no
    temporary directory left."""
    from phasematch import cli
    from phasematch.database_builder import build
    from phasematch.database_builder.verify import verify_bundle

    current = tmp_path / "current"
    shutil.copytree(server_bundles["bundle"], current)
    before = bundle_hash(current)
    real = getattr(build, writer)

    def full(path, *args, **kw):
        real(path, *args, **kw)  # a partial file on disk, as a real full disk leaves
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    monkeypatch.setattr(build, writer, full)
    synth = Path(server_bundles["biped"]).parent
    quad = synth / "quadruped" if (synth / "quadruped").is_dir() else synth / "quad"
    rc = cli.main(["reindex", str(current), "--character", f"biped={server_bundles['biped']}",
                   "--character", f"quad={quad}", "--out", str(current), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("phasematch reindex: error: "), err
    assert "No space left on device" in err[0] and "nothing was published" in err[0], err
    assert bundle_hash(current) == before
    verify_bundle(current, sample=5)  # every checksum as published
    assert sorted(p.name for p in tmp_path.iterdir()) == ["current"]  # no half bundle


# ------------------------------------------------------------------ slow and idle clients


def test_idle_connections_and_a_slow_body_do_not_keep_others_from_being_answered(server, body):
    """200 connections that never send a byte, and one client that sends half a body and
    then stops: meanwhile other requests are answered; then the slow body completes."""
    idle = [socket.create_connection(("127.0.0.1", server.port), timeout=30) for _ in range(200)]
    slow = socket.create_connection(("127.0.0.1", server.port), timeout=60)
    try:
        head = (f"POST /v1/match HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: {MEDIA_TYPE}\r\n"
                f"Content-Length: {len(body)}\r\n\r\n").encode()
        slow.sendall(head + body[: len(body) // 2])
        with server.client() as c:
            answered = [c.post("/v1/match", content=body, headers={"content-type": MEDIA_TYPE})
                        for _ in range(20)]
            assert [r.status_code for r in answered] == [200] * 20
            assert c.get("/readyz").status_code == 200
        slow.sendall(body[len(body) // 2:])
        reply = b""
        while b"\r\n\r\n" not in reply:
            chunk = slow.recv(65536)
            assert chunk, f"the slow client's connection closed: {reply!r}"
            reply += chunk
        assert reply.startswith(b"HTTP/1.1 200"), reply[:200]
    finally:
        slow.close()
        for s in idle:
            s.close()


# ------------------------------------------------------------------ a killed worker


def workers_of(pid: int) -> set[int]:
    """The uvicorn worker processes of a `serve --workers N` process (Linux /proc)."""
    out = set()
    for task in Path(f"/proc/{pid}/task").iterdir():
        for child in (task / "children").read_text().split():
            cmdline = Path(f"/proc/{child}/cmdline").read_bytes()
            if b"resource_tracker" not in cmdline:
                out.add(int(child))
    return out


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc")
def test_a_killed_worker_fails_only_its_requests_in_flight_and_is_replaced(
        server_bundles, server_logs, body):
    with run_server(server_bundles["bundle"], server_logs, workers=2) as s:
        deadline = time.monotonic() + WAIT_S
        while len(workers := workers_of(s.proc.pid)) < 2:
            assert time.monotonic() < deadline, f"workers: {workers}"
            time.sleep(0.1)
        # a new connection per request: the kernel spreads them over both workers
        with Load(s.url, body, threads=3, new_connections=True) as load:
            victim = min(workers)
            os.kill(victim, signal.SIGKILL)
            at_kill = load.count
            while len(now := workers_of(s.proc.pid)) < 2 or victim in now:
                assert time.monotonic() < deadline + WAIT_S, f"not replaced: {now}"
                assert s.proc.poll() is None, "the server exited"
                time.sleep(0.1)
            assert len(now - workers) == 1  # one new worker
            replaced = load.count
            load.wait_for(30)
        # after the replacement both workers answer again: a new connection each time
        answers = load.answers()
    failed = [a for a in answers if a[0] != 200]
    # only requests in flight when the worker died (one per load thread at most) fail,
    # and they fail as broken connections, never as server errors
    assert len(failed) <= 3, failed
    assert all(isinstance(status, str) for status, _ in failed), failed
    assert all(a[0] == 200 for s in load.seen for a in s[-10:])
    assert at_kill <= replaced
