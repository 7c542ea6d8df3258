"""The SDK, replay through the server and the load tester, against a real server process on
127.0.0.1 (started with `phasematch serve`, always stopped). What a healthy server cannot be
made to answer (500, 503, timeouts) is checked with httpx.MockTransport."""

from __future__ import annotations

import asyncio
import importlib
import itertools
import json
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

pytest.register_assert_rewrite("server_fixtures")
from server_fixtures import free_port, run_server

pytest_plugins = ["server_fixtures"]  # bundles

from phasematch import clients
from phasematch.clients import (
    ApiError,
    AsyncClient,
    BadRequest,
    Client,
    ConnectionFailed,
    MatchResult,
    NotReady,
    PhasematchError,
    ProtocolError,
    ServerError,
    Timeout,
)
from phasematch.clients.loadtest import is_loopback
from phasematch.clients.remote import ServerMatcher, target_from_bundle
from phasematch.clients.replay import (
    EngineMatcher,
    load_source,
    run_replay,
    target_from_engine,
)
from phasematch.motion import read_bvh

PUBLIC = ["ApiError", "AsyncClient", "AsyncStream", "BadRequest", "CharacterInfo", "Client",
          "ConnectionFailed", "Cost", "DatabaseInfo", "Databases", "Embedding", "Health",
          "MatchResult", "MatchSegment", "NotReady", "PhasematchError", "ProtocolError", "Query",
          "ServerError", "Stream", "Timeout"]
PRIVATE = ["phasematch.clients._client", "phasematch.clients._exceptions",
           "phasematch.clients._models", "phasematch.clients._bodies",
           "phasematch.clients._streams"]
CLI = [sys.executable, "-m", "phasematch.cli"]


# ------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def server(bundles, tmp_path_factory):
    with run_server(bundles["bundle"], tmp_path_factory.mktemp("client-server-logs")) as s:
        yield s


@pytest.fixture(scope="module")
def client(server):
    with Client(base_url=server.url, timeout=60.0) as c:
        yield c


@pytest.fixture(scope="module")
def source(bundles) -> Path:
    return sorted(Path(bundles["biped"]).glob("*.bvh"))[1]


@pytest.fixture(scope="module")
def positions(source) -> np.ndarray:
    return read_bvh(source).global_positions()


def window(positions: np.ndarray, end: int, frames: int = 33) -> np.ndarray:
    return positions[end - frames + 1:end + 1]


class Recording(httpx.HTTPTransport):
    """The real transport, remembering every request it was handed."""

    def __init__(self):
        super().__init__()
        self.requests: list[httpx.Request] = []

    def handle_request(self, request):
        self.requests.append(request)
        return super().handle_request(request)


# ------------------------------------------------------------------ the public surface


def test_public_surface_is_the_private_modules_all():
    assert clients.__all__ == sorted(PUBLIC)
    exported = set()
    for name in PRIVATE:
        module = importlib.import_module(name)
        assert module.__all__ == sorted(module.__all__), name
        assert all(hasattr(module, n) for n in module.__all__), name
        if name != "phasematch.clients._bodies":  # the request bodies are not re-exported
            exported |= set(module.__all__)
    assert exported == set(clients.__all__)
    for name in clients.__all__:
        obj = getattr(clients, name)
        assert obj.__module__ in PRIVATE, name
    assert set(clients.__all__) <= set(dir(clients))
    with pytest.raises(AttributeError):
        clients.NoSuchThing  # noqa: B018


def test_importing_the_sdk_loads_neither_torch_nor_the_server():
    code = ("import sys, phasematch.clients, phasematch.clients.replay, phasematch.clients.commands;"
            "assert 'httpx' not in sys.modules, 'lazy';"
            "from phasematch.clients import Client, AsyncClient, PhasematchError;"
            "import phasematch.clients.remote, phasematch.clients.loadtest;"
            "bad = [m for m in sys.modules if m == 'torch' or m.startswith('phasematch.server')];"
            "assert not bad, bad")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            check=False, timeout=120)
    assert result.returncode == 0, result.stderr


def test_exception_hierarchy():
    for cls in (ConnectionFailed, Timeout, ProtocolError, ApiError):
        assert issubclass(cls, PhasematchError)
    assert issubclass(BadRequest, ApiError) and issubclass(ServerError, ApiError)
    assert issubclass(NotReady, ServerError)
    assert not issubclass(PhasematchError, httpx.HTTPError)


def test_constructors_are_keyword_only_and_check_their_arguments():
    with pytest.raises(TypeError):
        Client("http://127.0.0.1:8000")  # type: ignore[misc]
    for bad in (dict(payload="xml"), dict(retries=-1), dict(retries=100), dict(timeout=0),
                dict(base_url="ftp://x"), dict(base_url="not a url")):
        with pytest.raises(ValueError):
            Client(**{"base_url": "http://127.0.0.1:1", **bad})


# ------------------------------------------------------------------ against the server


def test_match_json_and_binary_give_the_same_answer(client, positions):
    w = window(positions, 90).astype(np.float32).astype(np.float64)  # exact in both bodies
    as_json = client.match(w, character="biped", database="quad", fps=30)
    as_binary = client.match(w, character="biped", database="quad", fps=30, payload="binary")
    assert isinstance(as_json, MatchResult)
    assert as_json.results == as_binary.results and as_json.query == as_binary.query
    best = as_json.best
    info = client.databases()
    assert info.databases["quad"].clip_names[best.clip_index] == best.clip
    assert best.frames[0] == pytest.approx(best.frame) and best.playback_rate > 0
    assert isinstance(as_json.continuation, str) and as_json.bundle == info.bundle
    assert as_json.query.completed_frames == 0  # a whole second posted
    first = client.match(w[:5], character="biped", database="quad", fps=30)
    assert first.query.completed_frames == 33 - 5  # the server completed the rest


def test_match_warps_into_step_unless_told_not_to(client, positions):
    """Over a walk the footfall sync warps some answers (footfalls_synced > 0, frames no
    longer at one rate, the first frame kept); footfall_sync=False plays every one at its
    playback_rate."""
    warped = 0
    for end in range(60, len(positions), 25):
        w = window(positions, end)
        synced = client.match(w, character="biped", database="quad", fps=30).best
        plain = client.match(w, character="biped", database="quad", fps=30, footfall_sync=False).best
        assert plain.footfalls_synced == 0
        np.testing.assert_allclose(np.diff(plain.frames), plain.playback_rate, atol=2e-4)  # (4 decimals)
        assert synced.frames[0] == synced.frame  # (the match's first frame is kept)
        if synced.footfalls_synced:
            warped += 1
            assert not np.allclose(np.diff(synced.frames), synced.playback_rate, atol=2e-4)
    assert warped > 0


def test_match_returns_k_results_and_takes_a_start(client, positions):
    answer = client.match(window(positions, 60), character="biped", database="quad", fps=30, k=3,
                          start=(0, 5.0))
    totals = [r.cost.total for r in answer.results]
    assert len(totals) == 3 and totals == sorted(totals)


def test_embed_returns_a_phase_and_a_manifold_point(client, positions):
    e = client.embed(window(positions, 60), character="biped", fps=30)
    assert 0 <= e.phase <= 1 and e.frequency > 0 and isinstance(e.code, int)
    assert len(e.manifold) == len(e.amplitude) > 0


def test_databases_and_health(client, bundles):
    info = client.databases()
    manifest = json.loads((Path(bundles["bundle"]) / "manifest.json").read_text())
    assert info.bundle == manifest["bundle_hash"]
    assert set(info.characters) == {"biped", "quad"} and info.characters["biped"].fps == 30.0
    assert info.databases["quad"].clips == len(info.databases["quad"].clip_names) > 0
    assert info.character_for(info.characters["quad"].joints) == "quad"
    health = client.health()
    assert health.ready and health.bundle == info.bundle


def test_unknown_database_raises_bad_request_with_the_servers_error_and_detail(client, positions):
    with pytest.raises(BadRequest) as caught:
        client.match(window(positions, 60), character="biped", database="nope", fps=30)
    assert caught.value.status == 422 and caught.value.error == "unknown_database"
    assert "nope" in caught.value.detail
    with pytest.raises(BadRequest) as caught:
        client.match(window(positions, 60), character="biped", database="quad", fps=30,
                     continuation="forged.token")
    assert caught.value.status == 400 and caught.value.error == "bad_token"


def test_async_client_answers_like_the_client(server, client, positions):
    w = window(positions, 120)

    async def go():
        async with AsyncClient(base_url=server.url, timeout=60.0, payload="binary") as ac:
            answers = await asyncio.gather(*(ac.match(w, character="biped", database="quad", fps=30)
                                             for _ in range(3)))
            return answers, await ac.databases(), await ac.health()

    answers, info, health = asyncio.run(go())
    expected = client.match(w, character="biped", database="quad", fps=30, payload="binary")
    # concurrent requests may be embedded in one batch: equal to float32 rounding
    for a in answers:
        assert [(r.clip, r.frame) for r in a.results] == [(r.clip, r.frame) for r in expected.results]
        assert a.best.cost.total == pytest.approx(expected.best.cost.total, rel=1e-4)
    assert info == client.databases() and health.ready


def test_connection_refused_raises_connection_failed_after_bounded_retries():
    recording = Recording()
    t0 = time.monotonic()
    with Client(base_url=f"http://127.0.0.1:{free_port()}", retries=2, backoff=0.05,
                transport=recording) as c, pytest.raises(ConnectionFailed) as caught:
        c.databases()
    assert len(recording.requests) == 3  # one try and two retries
    assert time.monotonic() - t0 < 10
    assert isinstance(caught.value.__cause__, httpx.ConnectError)


def test_stream_passes_each_token_to_the_next_request(server, positions):
    recording = Recording()
    with Client(base_url=server.url, timeout=60.0, transport=recording) as c:
        stream = c.stream(character="biped", database="quad", fps=30)
        segments, starts, tokens = [], [], []
        for frame in positions:
            seg = stream.push(frame)
            if seg is not None:
                segments.append(seg)
                starts.append(stream.segment_start)
                tokens.append(stream.continuation)
            if len(segments) == 10:
                break
    assert len(segments) == 10
    sent = [json.loads(r.content) for r in recording.requests if r.url.path == "/v1/match"]
    assert len(sent) == 10
    assert "continuation" not in sent[0]
    assert [s["continuation"] for s in sent[1:]] == tokens[:-1]
    # the frames so far at the stream's start (the server completes the second before them)
    assert [np.shape(s["positions"]) for s in sent] == [(min(33, a + 1), positions.shape[1], 3)
                                                        for a in starts]
    # One output frame per source frame: each segment is asked for when the last ran out.
    assert starts[0] == 0
    assert [b - a for a, b in itertools.pairwise(starts)] == [len(s.frames) for s in segments[:-1]]


def test_replay_through_the_server_matches_the_in_process_online_replay(server, bundles, source):
    from phasematch.engine import Engine

    engine = Engine(bundles["bundle"])
    motion = load_source(source, engine.character("biped").fps)
    pos, fps = motion.global_positions(), motion.fps
    n = min(motion.n_frames, 200)
    local = EngineMatcher(engine, "biped", "quad", pos, fps, online=True)
    target, clip_frames = target_from_engine(engine, "quad")
    _, expected = run_replay(local, target, clip_frames, n, fps)
    with Client(base_url=server.url, timeout=60.0) as c:
        remote = ServerMatcher(c, "biped", "quad", pos, fps)
        target2, clip_frames2, version = target_from_bundle(bundles["bundle"], "quad")
        assert version == engine.version and clip_frames2 == clip_frames
        _, got = run_replay(remote, target2, clip_frames2, n, fps)
    assert len(got) == len(expected) > 3
    for e, g in zip(expected, got):
        assert (g.source_frame, g.clip) == (e.source_frame, e.clip)
        assert g.frames[0] == pytest.approx(e.frames[0], abs=1e-3)
        assert len(g.frames) == len(e.frames)
    assert all(g.continuation for g in got)


def test_replay_cli_through_the_server_writes_the_target_bvh(server, bundles, source, tmp_path):
    out, log = tmp_path / "quad.bvh", tmp_path / "log.json"
    result = subprocess.run(CLI + ["replay", str(source), "--target", "quad", "--server", server.url,
                                   "--bundle", str(bundles["bundle"]), "--out", str(out),
                                   "--log", str(log), "--fast", "--payload", "binary"],
                            capture_output=True, check=False, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    written, src = read_bvh(out), read_bvh(source)
    target, _, _ = target_from_bundle(bundles["bundle"], "quad")
    assert written.skeleton.names == target.skeleton.names
    assert written.n_frames == src.n_frames
    assert json.loads(log.read_text())["source_character"] == "biped"


def test_replay_cli_through_the_server_without_a_bundle_writes_the_same_bvh(server, bundles, source,
                                                                           tmp_path):
    """Without --bundle the target's skeleton and motion come from the motion endpoints:
    the same file as with the bundle's own arrays."""
    outs = {}
    for name, extra in (("server", []), ("bundle", ["--bundle", str(bundles["bundle"])])):
        outs[name] = tmp_path / f"{name}.bvh"
        result = subprocess.run(CLI + ["replay", str(source), "--target", "quad", "--server",
                                       server.url, "--out", str(outs[name]), "--fast"] + extra,
                                capture_output=True, check=False, text=True, timeout=300)
        assert result.returncode == 0, result.stderr
    assert outs["server"].read_text() == outs["bundle"].read_text()
    assert read_bvh(outs["server"]).n_frames == read_bvh(source).n_frames


def test_client_motion_is_the_bundles_motion_by_forward_kinematics(client, bundles):
    from phasematch.motion import Motion

    target, frames, _ = target_from_bundle(bundles["bundle"], "quad")
    table = client.clips("quad")
    assert [c["frames"] for c in table["clips"]] == [frames[i] for i in range(len(frames))]
    m = client.motion("quad", table["clips"][1]["name"], local=True)
    start = int(target.clip_starts[1])
    rot = np.asarray(target.rotations[start:start + frames[1]], dtype=np.float64)
    trans = np.asarray(target.translations[start:start + frames[1]], dtype=np.float64)
    assert np.array_equal(m["rotations"], rot.astype(np.float32))
    expected = Motion(target.skeleton, target.fps, rot, trans).global_positions()
    assert m["positions"].shape == expected.shape
    assert np.abs(m["positions"] - expected).max() < 1e-3 * np.abs(expected).max()


def test_loadtest_reports_the_requests_it_sent(server, source, tmp_path):
    out = tmp_path / "load.json"
    result = subprocess.run(CLI + ["loadtest", "--url", server.url, "--source", str(source),
                                   "--requests", "50", "--concurrency", "4", "--duration", "120",
                                   "--payload", "binary", "--json", str(out)],
                            capture_output=True, check=False, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    report = json.loads(out.read_text())
    assert report["requests"] == report["ok"] == 50 and report["errors"] == {}
    assert (report["character"], report["database"], report["concurrency"]) == ("biped", "quad", 4)
    assert set(report["latency_ms"]) == {"p50", "p95", "p99", "max", "mean"}
    assert 0 < report["client_overhead_ms"] and report["throughput_rps"] > 0
    assert "p99" in result.stdout and "client overhead" in result.stdout


def test_loadtest_refuses_a_non_loopback_url(source):
    result = subprocess.run(CLI + ["loadtest", "--url", "http://10.1.2.3:8000", "--source", str(source)],
                            capture_output=True, check=False, text=True, timeout=120)
    assert result.returncode == 2 and "--allow-remote" in result.stderr
    for url in ("http://127.0.0.1:8000", "http://127.8.9.10", "http://localhost:1", "http://[::1]:80"):
        assert is_loopback(url), url
    for url in ("http://10.1.2.3", "http://example.com", "https://128.0.0.1"):
        assert not is_loopback(url), url


# ------------------------------------------------------------------ what a healthy server never does


def _answer(status: int, body=None, **kw) -> httpx.Response:
    return httpx.Response(status, json=body, **kw) if body is not None else httpx.Response(status, **kw)


def _mock(handler, **kw) -> Client:
    return Client(base_url="http://phasematch.test", transport=httpx.MockTransport(handler),
                  backoff=0.001, **kw)


def test_5xx_raises_server_error_with_the_body():
    with (_mock(lambda r: _answer(500, {"error": "internal", "detail": "it broke"})) as c,
          pytest.raises(ServerError) as caught):
        c.databases()
    assert (caught.value.status, caught.value.error, caught.value.detail) == (500, "internal", "it broke")
    assert not isinstance(caught.value, NotReady)
    with (_mock(lambda r: _answer(502, content=b"<html>bad gateway</html>")) as c,
          pytest.raises(ServerError) as caught):
        c.databases()
    assert caught.value.error == "http_502"


def test_503_is_retried_then_raises_not_ready():
    calls = []

    def handler(request):
        calls.append(request)
        return _answer(503, {"error": "not_ready", "detail": "no bundle is loaded"})

    with _mock(handler, retries=3) as c, pytest.raises(NotReady) as caught:
        c.databases()
    assert len(calls) == 4 and caught.value.error == "not_ready"
    calls.clear()
    with _mock(handler, retries=3) as c:  # health reports it instead, at once
        health = c.health()
    assert not health.ready and health.detail == "no bundle is loaded" and len(calls) == 1


def test_503_then_success_is_answered():
    answers = iter([_answer(503, {"error": "not_ready", "detail": "x"}, headers={"Retry-After": "0"}),
                    _answer(200, {"status": "ready", "bundle": "abc"})])
    with _mock(lambda r: next(answers)) as c:
        assert not c.health().ready  # health does not retry 503 ...
    answers = iter([_answer(503, {"error": "not_ready", "detail": "x"}),
                    _answer(200, {"characters": {}, "databases": {}, "format": "f", "bundle": "b"})])
    with _mock(lambda r: next(answers)) as c:
        assert c.databases().bundle == "b"  # ... every other call does


def test_transport_failures_are_mapped_never_leaked():
    def raiser(exc_type):
        def handler(request):
            raise exc_type("boom", request=request)
        return handler

    cases = [(httpx.ReadTimeout, Timeout), (httpx.ConnectTimeout, ConnectionFailed),
             (httpx.ConnectError, ConnectionFailed), (httpx.RemoteProtocolError, ConnectionFailed),
             (httpx.ReadError, ConnectionFailed)]
    for httpx_exc, ours in cases:
        with _mock(raiser(httpx_exc), retries=1) as c, pytest.raises(ours) as caught:
            c.databases()
        assert isinstance(caught.value.__cause__, httpx_exc)
        assert not isinstance(caught.value, httpx.HTTPError)


def test_answers_that_are_not_the_api_raise_protocol_error():
    for answer in (_answer(200, content=b"not json"), _answer(200, {"results": "nope"})):
        with _mock(lambda r, a=answer: a) as c, pytest.raises(ProtocolError):
            c.match(np.zeros((33, 4, 3)), character="biped", database="quad", fps=30)


def test_api_key_is_sent_as_a_bearer_token():
    seen = []

    def handler(request):
        seen.append(request.headers.get("authorization"))
        return _answer(200, {"status": "ready", "bundle": "b"})

    with _mock(handler, api_key="k-123") as c:
        c.health()
    assert seen == ["Bearer k-123"]


def test_async_client_maps_errors_too():
    async def go():
        async with AsyncClient(base_url="http://phasematch.test", backoff=0.001, retries=1,
                               transport=httpx.MockTransport(
                                   lambda r: _answer(404, {"error": "not_found", "detail": "nope"}))) as c:
            await c.databases()

    with pytest.raises(BadRequest) as caught:
        asyncio.run(go())
    assert (caught.value.status, caught.value.error) == (404, "not_found")


def test_stream_waits_for_the_segment_to_run_out_and_sends_its_first_frames_as_they_are():
    sent = []
    info = {"characters": {"biped": {"fps": 30.0, "window": 5, "joints": ["a", "b"]}},
            "databases": {"quad": {"clips": 1, "frames": 100, "fps": 30.0, "clip_names": ["c"]}},
            "format": "f", "bundle": "b"}

    def handler(request):
        if request.url.path == "/v1/databases":
            return _answer(200, info)
        body = json.loads(request.content)
        sent.append(body)
        n = len(sent)
        return _answer(200, {"results": [{"clip": "c", "clip_index": 0, "frame": 0.0,
                                          "frames": [0.0, 1.0, 2.0], "next_frame": 3.0,
                                          "playback_rate": 1.0,
                                          "cost": {"total": 0, "phase": 0, "pose": 0, "frequency": 0}}],
                             "query": {"phase": 0, "frequency": 1, "code": 0, "cycle_frames": 30},
                             "continuation": f"token-{n}", "bundle": "b"})

    frames = np.arange(20 * 2 * 3, dtype=float).reshape(20, 2, 3)
    with _mock(handler) as c:
        stream = c.stream(character="biped", database="quad", fps=30)
        due = [stream.push(f) is not None for f in frames[:7]]
        assert due == [True, False, False, True, False, False, True]
        assert stream.push(frames[7:9]) is None and stream.push(frames[9:]) is not None
    first = np.array(sent[0]["positions"])
    assert first.shape == (1, 2, 3) and (first == frames[0]).all()  # the server completes it
    assert np.array_equal(np.array(sent[1]["positions"]), frames[:4])
    assert np.array_equal(np.array(sent[3]["positions"]), frames[-7:])
    assert [s.get("continuation") for s in sent] == [None, "token-1", "token-2", "token-3"]


def test_stream_drops_a_refused_token_and_asks_again_without_it():
    sent = []
    answer = {"results": [{"clip": "c", "clip_index": 0, "frame": 0.0, "frames": [0.0],
                           "next_frame": 1.0, "playback_rate": 1.0,
                           "cost": {"total": 0, "phase": 0, "pose": 0, "frequency": 0}}],
              "query": {"phase": 0, "frequency": 1, "code": 0, "cycle_frames": 30},
              "continuation": "expired", "bundle": "b"}

    def handler(request):
        body = json.loads(request.content)
        sent.append(body.get("continuation"))
        if body.get("continuation"):
            return _answer(400, {"error": "bad_token", "detail": "the continuation token expired"})
        return _answer(200, answer)

    with _mock(handler) as c:
        stream = c.stream(character="biped", database="quad", fps=30, window=5)
        stream._state.character_fps = 30.0  # known: no GET /v1/databases
        assert stream.push(np.zeros((2, 3))) is not None
        assert stream.push(np.zeros((2, 3))) is not None
    assert sent == [None, "expired", None]
