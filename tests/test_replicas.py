"""Two `phasematch serve` replicas with one secret behind a real nginx, all on loopback:
streams alternate between the replicas, and a rolling change of bundle (one replica at a
time) under a bounded load fails no request. Skipped where nginx is not installed."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

pytest.register_assert_rewrite("server_fixtures", "nginx_fixtures")
from nginx_fixtures import nginx_binary, run_nginx
from server_fixtures import free_port, run_server

from phasematch.clients import BadRequest, Client
from phasematch.motion import read_bvh

pytest_plugins = ["server_fixtures"]  # server_bundles, server_logs

WAIT_S = 120.0  # bound of every wait below; never asserted on as a speed


def bundle_hash(path: Path) -> str:
    return json.loads((Path(path) / "manifest.json").read_text())["bundle_hash"]


class Replica:
    """One `phasematch serve` on a fixed port, restartable on another bundle."""

    def __init__(self, bundle: Path, logs: Path):
        self.port, self.logs = free_port(), logs
        self._cm = None
        self.start(bundle)

    def start(self, bundle: Path) -> None:
        self._cm = run_server(bundle, self.logs, admin=None, port=self.port)
        self.server = self._cm.__enter__()

    def stop(self) -> None:
        if self._cm is not None:
            cm, self._cm = self._cm, None
            cm.__exit__(None, None, None)

    def match_requests(self) -> float:
        text = httpx.get(self.server.url + "/metrics", timeout=30).text
        return sum(float(line.rsplit(" ", 1)[1]) for line in text.splitlines()
                   if line.startswith("phasematch_requests_total{") and 'route="/v1/match"' in line)


@pytest.fixture(scope="module")
def replicas(server_bundles, server_logs, tmp_path_factory):
    nginx_binary()  # skip before starting anything
    pair = [Replica(server_bundles["bundle"], server_logs) for _ in range(2)]
    try:
        with run_nginx([r.port for r in pair], tmp_path_factory.mktemp("nginx")) as url:
            yield pair, url
    finally:
        for r in pair:
            r.stop()


@pytest.fixture(scope="module")
def walk(server_bundles) -> np.ndarray:
    runs = sorted(Path(server_bundles["biped"]).glob("*_run-*.bvh"))
    files = [f for f in runs if "mirror" not in f.name] or sorted(
        Path(server_bundles["biped"]).glob("*.bvh"))
    return read_bvh(files[0]).global_positions()


def play(client: Client, positions: np.ndarray, segments: int) -> list:
    """The SDK's Stream fed frame by frame until `segments` segments were asked for."""
    stream = client.stream(character="biped", database="quad", fps=30)
    out = []
    for frame in positions:
        if stream.push(frame) is not None:
            out.append(stream.result)
            if len(out) == segments:
                break
    assert len(out) == segments
    return out


def test_a_stream_through_nginx_alternates_replicas_and_answers_as_one_replica(replicas, walk):
    pair, url = replicas
    before = [r.match_requests() for r in pair]
    with Client(base_url=pair[0].server.url, timeout=60) as one:
        alone = play(one, walk, 8)
    with Client(base_url=url, timeout=60, max_connections=1) as lb:
        through = play(lb, walk, 8)
    assert [a.results for a in through] == [a.results for a in alone]
    # round robin: both replicas answered (and kept continuing each other's tokens)
    served = [r.match_requests() - b for r, b in zip(pair, before)]
    assert served[1] >= 3 and served[0] >= 8 + 3, served


def test_a_rolling_change_of_bundle_fails_no_request(replicas, walk, server_bundles):
    pair, url = replicas
    old, new = bundle_hash(server_bundles["bundle"]), bundle_hash(server_bundles["bundle2"])
    answers: list[list[str]] = [[], []]
    failures: list[str] = []
    refused_tokens = [0]
    stop = threading.Event()

    def load(i: int) -> None:
        with Client(base_url=url, timeout=60, payload="binary", max_connections=1) as c:
            match = c.match

            def counting(*args, **kw):  # the stream's restarts on bad_token, counted
                try:
                    return match(*args, **kw)
                except BadRequest as exc:
                    if exc.error == "bad_token":
                        refused_tokens[0] += 1
                    raise

            c.match = counting
            stream = c.stream(character="biped", database="quad", fps=30)
            # bounded in time, not in pushes: a count ran out while a replica restarted on a
            # slow machine, and the waits below then saw no answers
            deadline, n = time.monotonic() + 4 * WAIT_S, 0
            while not stop.is_set() and time.monotonic() < deadline:
                n += 1
                try:
                    if stream.push(walk[(n * 3) % len(walk)]) is not None:
                        answers[i].append(stream.result.bundle)
                except Exception as exc:  # noqa: BLE001 (any failure is the finding)
                    failures.append(f"{type(exc).__name__}: {exc}")
                    return

    def wait_for(what: str, done) -> None:
        deadline = time.monotonic() + WAIT_S
        while not done():
            assert not failures, failures[:3]
            assert time.monotonic() < deadline, f"gave up waiting for {what}"
            time.sleep(0.05)

    threads = [threading.Thread(target=load, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    try:
        count = lambda: sum(map(len, answers))
        wait_for("the load to start", lambda: count() >= 20)
        for k, replica in enumerate(pair):
            replica.stop()  # nginx sends everything to the other replica meanwhile
            seen = count()
            wait_for("answers while one replica is down", lambda s=seen: count() >= s + 10)
            replica.start(server_bundles["bundle2"])
            seen = count()
            if k == 0:  # A and B both serving: streams alternate and restart on bad_token
                wait_for("a token refused by the other bundle", lambda: refused_tokens[0] > 0)
            wait_for("answers after the restart", lambda s=seen: count() >= s + 10)
        seen = count()
        wait_for("answers from bundle B only", lambda s=seen: count() >= s + 20)
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=WAIT_S)
    assert not failures, failures[:3]
    every = answers[0] + answers[1]
    assert old in every and new in every
    assert all(a[-5:] == [new] * 5 for a in answers)
