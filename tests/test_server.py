"""The HTTP service, end to end: real uvicorn processes on 127.0.0.1 serving a real bundle
built from synthetic data. Bounded in requests and time; nothing asserts on speed."""

from __future__ import annotations

import base64
import itertools
import json
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import pytest

pytest.register_assert_rewrite("server_fixtures")
from server_fixtures import ADMIN, SECRET, run_server

from phasematch.engine import Engine
from phasematch.engine.core import REACT_SECONDS
from phasematch.motion import read_bvh
from phasematch.server.tokens import Continuation, TokenSigner
from phasematch.wire import MEDIA_TYPE, encode_match

pytest_plugins = ["server_fixtures"]  # server_bundles, server_logs, server, api

BIN = {"content-type": MEDIA_TYPE}


def biped_clips(folder: Path) -> list[Path]:
    files = sorted(Path(folder).glob("*.bvh"))
    assert files, f"no BVH files in {folder}"
    return files


@pytest.fixture(scope="module")
def biped_positions(server_bundles) -> np.ndarray:
    """A biped clip that starts running (a steady gait from its first second)."""
    files = biped_clips(server_bundles["biped"])
    runs = [f for f in files if "_run-" in f.name and "mirror" not in f.name]
    return read_bvh(runs[0] if runs else files[0]).global_positions()


@pytest.fixture(scope="module")
def info(api) -> dict:
    return api.get("/v1/databases").json()


def window(positions: np.ndarray, end: int, frames: int = 31) -> np.ndarray:
    return positions[end - frames + 1:end + 1]


def match_body(positions: np.ndarray, **kw) -> dict:
    return {"character": "biped", "database": "quad", "fps": 30.0,
            "positions": positions if isinstance(positions, list) else np.asarray(positions).tolist(),
            **kw}


def assert_error(response: httpx.Response, status: int, code: str, detail: str | None = None
                 ) -> None:
    """The error body: its code, and (given) the detail a client shows, word for word."""
    assert response.status_code == status, response.text
    body = response.json()
    assert set(body) == {"error", "detail"}, body
    assert body["error"] == code, body
    assert isinstance(body["detail"], str) and body["detail"]
    if detail is not None:
        assert body["detail"] == detail, body


# ------------------------------------------------------------------ the basics


def test_databases_lists_characters_databases_and_bundle(info, server_bundles):
    manifest = json.loads((Path(server_bundles["bundle"]) / "manifest.json").read_text())
    assert info["bundle"] == manifest["bundle_hash"]
    assert info["format"] == manifest["format"]
    assert set(info["characters"]) == {"biped", "quad"}
    assert info["characters"]["biped"]["fps"] == 30.0
    assert len(info["characters"]["biped"]["joints"]) > 0
    assert info["databases"]["quad"]["clips"] == len(info["databases"]["quad"]["clip_names"]) > 0


def test_biped_window_returns_a_quadruped_segment(api, info, biped_positions):
    r = api.post("/v1/match", json=match_body(window(biped_positions, 60)))
    assert r.status_code == 200, r.text
    answer = r.json()
    assert answer["bundle"] == info["bundle"]
    assert isinstance(answer["continuation"], str)
    assert set(answer["query"]) == {"phase", "frequency", "code", "cycle_frames", "completed_frames"}
    assert answer["query"]["completed_frames"] == 0  # a whole second posted
    (best,) = answer["results"]
    assert best["clip"] in info["databases"]["quad"]["clip_names"]
    assert info["databases"]["quad"]["clip_names"][best["clip_index"]] == best["clip"]
    assert set(best["cost"]) == {"total", "phase", "pose", "frequency", "speed"}
    assert best["playback_rate"] > 0
    frames = np.array(best["frames"])
    assert len(frames) >= 2 and np.all(np.diff(frames) > 0)
    assert frames[0] == pytest.approx(best["frame"])
    assert best["next_frame"] > frames[-1]


def test_match_returns_k_results_best_first(api, biped_positions):
    r = api.post("/v1/match", json=match_body(window(biped_positions, 60), k=3))
    assert r.status_code == 200, r.text
    totals = [x["cost"]["total"] for x in r.json()["results"]]
    assert len(totals) == 3 and totals == sorted(totals)


def test_binary_body_gives_the_same_answer_as_json(api, biped_positions):
    w = window(biped_positions, 90).astype(np.float32)
    as_json = api.post("/v1/match", json=match_body(w.astype(np.float64))).json()
    header = {"character": "biped", "database": "quad", "fps": 30.0}
    as_binary = api.post("/v1/match", content=encode_match(header, w), headers=BIN)
    assert as_binary.status_code == 200, as_binary.text
    assert as_binary.json()["results"] == as_json["results"]
    assert as_binary.json()["query"] == as_json["query"]


def test_concurrent_requests_get_the_answers_each_gets_alone(server, biped_positions):
    """The match thread embeds the requests waiting together: each answer must still be
    its own (and a bad request among them gets its own error, the others their answers).
    A batch runs other encoder kernels than a single window: equal to float32 rounding."""
    ends = list(range(40, 160, 10))
    bodies = [match_body(window(biped_positions, e)) for e in ends]
    bodies.insert(5, match_body(window(biped_positions, 60)[:, :3]))  # wrong joint count
    bodies.insert(7, match_body(window(biped_positions, 70), start={"clip": 0, "frame": 1e8}))
    bodies.insert(9, match_body(window(biped_positions, 80), k=3))  # brute force, in the round
    bodies.insert(11, match_body(window(biped_positions, 90), start={"clip": 1, "frame": 10}))
    with httpx.Client(base_url=server.url, timeout=30) as c:
        alone = [c.post("/v1/match", json=b) for b in bodies]
    barrier = threading.Barrier(len(bodies))

    def post(body):
        with httpx.Client(base_url=server.url, timeout=30) as c:
            barrier.wait()
            return c.post("/v1/match", json=body)

    with ThreadPoolExecutor(len(bodies)) as pool:
        together = list(pool.map(post, bodies))
    for a, t in zip(alone, together):
        assert a.status_code == t.status_code
        if a.status_code == 200:
            for ra, rt in zip(a.json()["results"], t.json()["results"], strict=True):
                assert (rt["clip"], rt["frame"]) == (ra["clip"], ra["frame"])
                assert rt["cost"] == pytest.approx(ra["cost"], rel=1e-4, abs=1e-6)
            assert t.json()["query"] == pytest.approx(a.json()["query"], rel=1e-5, abs=1e-6)
        else:
            assert t.json() == a.json()
    assert_error(together[5], 422, "bad_shape")
    assert_error(together[7], 422, "bad_frame")
    assert len(together[9].json()["results"]) == 3
    started = together[11].json()["results"][0]  # the start is used: continued, or a pose paid
    assert started["continued"] or started["cost"]["pose"] > 0
    with httpx.Client(base_url=server.url) as c:
        assert "phasematch_match_batch_size_count" in c.get("/metrics").text


def test_match_is_answered_inside_guard_ahead_of_routing_and_still_documented():
    """POST /v1/match skips FastAPI's routing (server throughput): its endpoint must sit
    inside Guard (body limit, metrics), and the schema must still describe both bodies."""
    from phasematch.server.app import create_app
    from phasematch.server.middleware import Guard
    from phasematch.server.routes.match import MatchEndpoint
    from phasematch.server.settings import Settings

    app = create_app(Settings())
    assert [m.cls for m in app.user_middleware] == [Guard, MatchEndpoint]
    content = app.openapi()["paths"]["/v1/match"]["post"]["requestBody"]["content"]
    assert set(content) == {"application/json", MEDIA_TYPE}


def test_embed_returns_phase_frequency_code_amplitude_and_manifold(api, biped_positions):
    r = api.post("/v1/embed", json={"character": "biped", "fps": 30,
                                    "positions": window(biped_positions, 60).tolist()})
    assert r.status_code == 200, r.text
    e = r.json()
    assert 0 <= e["phase"] < 1.0 + 1e-9 and e["frequency"] > 0
    assert isinstance(e["code"], int)
    assert len(e["manifold"]) == len(e["amplitude"]) > 0
    assert all(len(a) == 2 for a in e["amplitude"])


def test_health_readiness_and_metrics(api, info, biped_positions):
    assert api.get("/healthz").json() == {"status": "ok"}
    assert api.get("/readyz").json() == {"status": "ready", "bundle": info["bundle"],
                                         "disk": "as loaded"}
    api.post("/v1/match", json=match_body(window(biped_positions, 60)))
    text = api.get("/metrics").text
    assert 'phasematch_requests_total{method="POST",route="/v1/match",status="200"}' in text
    assert "phasematch_request_seconds_bucket" in text
    assert 'phasematch_engine_seconds_count{database="quad",stage="search"}' in text
    assert "phasematch_match_cost_bucket" in text
    assert f'hash="{info["bundle"]}"' in text
    assert api.get("/docs").status_code == 200
    assert "/v1/match" in api.get("/openapi.json").json()["paths"]


def test_server_process_never_imports_torch(server, server_bundles):
    maps = Path(f"/proc/{server.proc.pid}/maps")
    if maps.exists():
        assert "torch" not in maps.read_text()
    code = ("import sys\n"
            "from fastapi.testclient import TestClient\n"
            "from phasematch.server.app import create_app\n"
            "from phasematch.server.settings import Settings\n"
            f"app = create_app(Settings(bundle={str(server_bundles['bundle'])!r}))\n"
            "with TestClient(app) as c:\n"
            "    assert c.get('/readyz').status_code == 200\n"
            "print('torch' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=False, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "False"


# ------------------------------------------------------------------ streaming


def stream(post, positions: np.ndarray, segments: int = 10, use_token: bool = True) -> list[dict]:
    """Play `segments` segments: each window ends where the previous segment's output ended."""
    end, token, out = 30, None, []
    for _ in range(segments):
        body = match_body(window(positions, end))
        if use_token and token:
            body["continuation"] = token
        r = post(body)
        assert r.status_code == 200, r.text
        answer = r.json()
        out.append(answer)
        token = answer["continuation"]
        end += len(answer["results"][0]["frames"])
        assert end < len(positions)
    return out


def test_streaming_with_the_token_continues_where_the_last_segment_ended(
        api, biped_positions, server_bundles):
    from phasematch.engine import Engine

    answers = stream(lambda b: api.post("/v1/match", json=b), biped_positions)
    engine = Engine(server_bundles["bundle"])  # in the test process: to recompute pose costs
    db = engine.databases["quad"]
    weight = engine.match_config.lambda_pose
    end = 30 + len(answers[0]["results"][0]["frames"])
    token_pose, free_pose, continued = [], [], 0

    def pose_cost(r, j_start):
        j = db.index.database.pose[int(db.clip_starts[r["clip_index"]] + r["frame"])]
        return weight * float(np.square(np.asarray(j, np.float64) - j_start).sum())

    for prev, cur in itertools.pairwise(answers):
        p, c = prev["results"][0], cur["results"][0]
        continued += c["clip_index"] == p["clip_index"] and abs(c["frame"] - p["next_frame"]) <= 2
        clip = p["clip_index"]
        j_start = engine.start_pose(db, (clip, min(p["next_frame"], db.clips[clip].frames - 1)))
        # The server used the pose of the frame the token names ...
        assert c["cost"]["pose"] == pytest.approx(pose_cost(c, j_start), rel=1e-6, abs=1e-9)
        # ... and no token (pose term off) lands further from it.
        free = api.post("/v1/match", json=match_body(window(biped_positions, end))).json()
        token_pose.append(c["cost"]["pose"])
        free_pose.append(pose_cost(free["results"][0], j_start))
        end += len(c["frames"])
    assert all(t <= f + 1e-6 for t, f in zip(token_pose, free_pose)), (token_pose, free_pose)
    assert sum(token_pose) < sum(free_pose) or sum(free_pose) == 0, (token_pose, free_pose)
    print(f"continued in place: {continued}/9; pose cost with token {sum(token_pose):.3f}, "
          f"without {sum(free_pose):.3f}")
    # The token carries exactly (clip, next_frame): an explicit start gives the same answer.
    p = answers[3]["results"][0]
    end = 30 + sum(len(a["results"][0]["frames"]) for a in answers[:4])
    body = match_body(window(biped_positions, end))
    by_start = api.post("/v1/match", json={**body, "start": {"clip": p["clip"], "frame": p["next_frame"]}})
    by_index = api.post("/v1/match", json={**body, "start": {"clip": p["clip_index"],
                                                             "frame": p["next_frame"]}})
    assert by_start.json()["results"] == answers[4]["results"] == by_index.json()["results"]


def test_a_server_side_session_streams_like_the_token(api, biped_positions):
    by_token = stream(lambda b: api.post("/v1/match", json=b), biped_positions)
    r = api.post("/v1/sessions", json={"character": "biped", "database": "quad"})
    assert r.status_code == 201, r.text
    sid = r.json()["session"]
    by_session = stream(lambda b: api.post("/v1/match", json={**b, "session": sid}),
                        biped_positions, use_token=False)
    assert [a["results"] for a in by_session] == [a["results"] for a in by_token]
    body = match_body(window(biped_positions, 60))
    assert_error(api.post("/v1/match", json={**body, "session": sid, "database": "biped"}),
                 400, "session_mismatch")
    assert_error(api.post("/v1/match", json={**body, "session": sid,
                                             "continuation": by_token[0]["continuation"]}),
                 422, "invalid_request")
    assert api.delete(f"/v1/sessions/{sid}").status_code == 204
    assert_error(api.post("/v1/match", json={**body, "session": sid}), 404, "unknown_session")
    assert_error(api.delete(f"/v1/sessions/{sid}"), 404, "unknown_session")
    assert_error(api.post("/v1/sessions", json={"character": "biped", "database": "nope"}),
                 422, "unknown_database")


def test_sessions_are_capped_and_expire(server_bundles, server_logs):
    env = {"PHASEMATCH_MAX_SESSIONS": "2", "PHASEMATCH_SESSION_TTL_S": "1"}
    with run_server(server_bundles["bundle"], server_logs, extra_env=env) as srv, srv.client() as c:
        new = {"character": "biped", "database": "quad"}
        assert c.post("/v1/sessions", json=new).status_code == 201
        assert c.post("/v1/sessions", json=new).status_code == 201
        assert_error(c.post("/v1/sessions", json=new), 429, "too_many_sessions")
        time.sleep(1.2)  # both idle past their TTL: room again
        assert c.post("/v1/sessions", json=new).status_code == 201


def test_a_stream_alternated_over_two_processes_gives_the_same_answers(
        api, server_bundles, server_logs, biped_positions):
    one = stream(lambda b: api.post("/v1/match", json=b), biped_positions)
    with run_server(server_bundles["bundle"], server_logs, admin=None) as other, other.client() as b:
        clients = [api, b]
        calls = iter(range(100))
        two = stream(lambda body: clients[next(calls) % 2].post("/v1/match", json=body),
                     biped_positions)
        assert_error(b.post("/v1/admin/reload", headers={"Authorization": f"Bearer {ADMIN}"}),
                     404, "admin_disabled")
    assert [a["results"] for a in one] == [a["results"] for a in two]


def test_serve_with_two_workers_shares_one_generated_secret(server_bundles, server_logs,
                                                            biped_positions):
    with run_server(server_bundles["bundle"], server_logs, secret=None, admin=None,
                    workers=2) as s:
        # A new connection per request: the kernel spreads them over both workers; a token
        # signed by one worker must be accepted by the other.
        answers = stream(lambda b: httpx.post(s.url + "/v1/match", json=b, timeout=30.0),
                         biped_positions, segments=8)
    assert len(answers) == 8


# ------------------------------------------------------------------ hot reload


def test_hot_reload_under_load_fails_no_request_and_switches_bundles(
        server_bundles, server_logs, biped_positions):
    new_hash = json.loads((Path(server_bundles["bundle2"]) / "manifest.json").read_text())["bundle_hash"]
    body = encode_match({"character": "biped", "database": "quad", "fps": 30.0},
                        window(biped_positions, 60).astype(np.float32))
    with run_server(server_bundles["bundle"], server_logs) as s, s.client() as admin:
        old_hash = admin.get("/readyz").json()["bundle"]
        assert old_hash != new_hash
        seen: list[list[tuple[int, str]]] = [[], []]
        stop = threading.Event()

        def load(i: int) -> None:
            after = 0  # requests sent once the reload has been answered
            with s.client() as c:
                for _ in range(1000):  # bounded; normally far fewer
                    try:
                        r = c.post("/v1/match", content=body, headers=BIN)
                        seen[i].append((r.status_code, r.json().get("bundle", r.text)))
                    except httpx.HTTPError as exc:
                        seen[i].append((-1, repr(exc)))
                    after += stop.is_set()
                    if after >= 20:
                        break

        threads = [threading.Thread(target=load, args=(i,)) for i in range(2)]
        for t in threads:
            t.start()
        try:
            while sum(map(len, seen)) < 20:
                time.sleep(0.02)
            assert_error(admin.post("/v1/admin/reload", json={"bundle": str(server_bundles["bundle2"])}),
                         401, "unauthorized")
            assert_error(admin.post("/v1/admin/reload", headers={"Authorization": "Bearer wrong"},
                                    json={"bundle": str(server_bundles["bundle2"])}),
                         403, "forbidden")
            auth = {"Authorization": f"Bearer {ADMIN}"}
            r = admin.post("/v1/admin/reload", headers=auth, json={"bundle": str(server_bundles["bundle2"])})
            assert r.status_code == 200, r.text
            assert r.json()["bundle"] == new_hash and r.json()["previous"] == old_hash
            # A bundle that fails verification is refused; the new one keeps serving.
            refused = admin.post("/v1/admin/reload", headers=auth, json={"bundle": str(s.log)})
            assert_error(refused, 409, "bundle_refused")
            time.sleep(0.2)
            stop.set()
        finally:
            stop.set()
            for t in threads:
                t.join(timeout=120)
        assert admin.get("/readyz").json()["bundle"] == new_hash
        metrics = admin.get("/metrics").text
    results = seen[0] + seen[1]
    failed = [x for x in results if x[0] != 200]
    assert not failed, failed[:5]
    hashes = [h for _, h in results]
    assert old_hash in hashes and new_hash in hashes
    assert all(t[-1][1] == new_hash for t in seen)
    assert 'phasematch_reloads_total{outcome="ok"} 1.0' in metrics


def test_sighup_reloads_the_bundle_it_serves(server, api, info):
    if not hasattr(signal, "SIGHUP"):
        pytest.skip("no SIGHUP on this platform")
    server.proc.send_signal(signal.SIGHUP)
    deadline = time.monotonic() + 60
    while 'phasematch_reloads_total{outcome="ok"}' not in api.get("/metrics").text:
        assert server.proc.poll() is None, "the server died on SIGHUP"
        assert time.monotonic() < deadline, "no reload after SIGHUP"
        time.sleep(0.1)
    assert api.get("/readyz").json()["bundle"] == info["bundle"]


# ------------------------------------------------------------------ bad input


@pytest.fixture(scope="module")
def good(biped_positions) -> np.ndarray:
    return window(biped_positions, 60)


def raw_json(api, text: str) -> httpx.Response:
    return api.post("/v1/match", content=text.encode(), headers={"content-type": "application/json"})


def test_match_rejects_positions_with_the_wrong_number_of_joints(api, good, info):
    joints = len(info["characters"]["biped"]["joints"])
    assert_error(api.post("/v1/match", json=match_body(good[:, :5])), 422, "bad_shape",
                 f"positions must be frames x {joints} joints x 3 for 'biped', got 31x5x3")


def test_match_rejects_ragged_positions(api, good):
    rows = good.tolist()
    rows[3] = rows[3][:-1]
    assert_error(api.post("/v1/match", json=match_body(rows)), 422, "bad_shape")


def test_match_rejects_positions_that_are_not_frames_joints_xyz(api, good):
    assert_error(api.post("/v1/match", json=match_body(good[:, :, :2])), 422, "invalid_request")
    assert_error(api.post("/v1/match", json=match_body(good[:, 0])), 422, "invalid_request")


def test_match_rejects_positions_that_are_not_numbers_and_bodies_that_are_not_objects(api, good):
    rows = good.tolist()
    rows[2][1][0] = None  # numpy reads null as NaN
    assert_error(api.post("/v1/match", json=match_body(rows)), 422, "not_finite")
    rows[2][1][0] = {"x": 1}
    assert_error(api.post("/v1/match", json=match_body(rows)), 422, "bad_shape")
    for value in ("1.5", True):  # numpy would take them as numbers; the schema says number
        rows[2][1][0] = value
        assert_error(api.post("/v1/match", json=match_body(rows)), 422, "bad_shape")
    assert_error(api.post("/v1/match", json=[match_body(good)]), 422, "invalid_request")
    assert_error(api.post("/v1/match", json=match_body([])), 422, "invalid_request")
    body = match_body(good)
    del body["positions"]
    assert_error(api.post("/v1/match", json=body), 422, "invalid_request")


def test_a_window_shorter_than_one_second_is_completed_as_the_engine_completes_it(
        api, good, server_bundles):
    """A stream's first frames, as the SDK's Stream sends them: the query is the engine's
    (Engine.posted_tail: the second before them from the biped's own database; the synthetic
    gait repeats exactly, so which cycle it comes from may differ in the last bit), and the
    answer plays a quarter second at most (the next query knows more of the source)."""
    engine = Engine(server_bundles["bundle"])
    for short in (good[-10:], good[-1:]):
        r = api.post("/v1/match", json=match_body(short))
        assert r.status_code == 200, r.text
        got, want = r.json(), engine.match("biped", "quad", short, 30.0)
        assert got["query"]["frequency"] == pytest.approx(want.query["frequency"], rel=1e-3)
        assert abs((got["query"]["phase"] - want.query["phase"] + 0.5) % 1.0 - 0.5) < 1e-3
        assert 1 <= len(got["results"][0]["frames"]) <= round(REACT_SECONDS * 30)
        assert got["query"]["completed_frames"] == want.query["completed_frames"] == 33 - len(short)


def test_match_rejects_nan_positions(api, good):
    rows = good.tolist()
    rows[5][2][1] = float("nan")
    text = json.dumps(match_body(rows))  # Python writes NaN, as many clients do
    assert "NaN" in text
    assert_error(raw_json(api, text), 422, "not_finite")
    bad = good.astype(np.float32).copy()
    bad[-1, 0, 0] = np.inf
    r = api.post("/v1/match", content=encode_match({"character": "biped", "database": "quad",
                                                    "fps": 30.0}, bad), headers=BIN)
    assert_error(r, 422, "not_finite")


def test_match_rejects_huge_coordinates(api, good):
    assert_error(api.post("/v1/match", json=match_body(good * 1e300)), 422, "out_of_range")


def test_match_rejects_unknown_character_and_database(api, good):
    assert_error(api.post("/v1/match", json=match_body(good, character="cat")), 422,
                 "unknown_character", "unknown character 'cat'; known: biped, quad")
    assert_error(api.post("/v1/match", json=match_body(good, database="cat")), 422,
                 "unknown_database", "unknown database 'cat'; known: biped, quad")


def test_match_rejects_joint_names_that_do_not_match(api, good, info):
    names = info["characters"]["biped"]["joints"]
    assert api.post("/v1/match", json=match_body(good, joints=names)).status_code == 200
    assert_error(api.post("/v1/match", json=match_body(good, joints=names[::-1])), 422, "bad_joints")


def test_match_rejects_an_unusable_fps(api, good):
    assert_error(api.post("/v1/match", json=match_body(good, fps=500.0)), 422, "bad_fps",
                 "fps 500 is unusable for 'biped'; send 30 fps (accepted 15 to 120)")
    assert_error(api.post("/v1/match", json=match_body(good, fps=0)), 422, "invalid_request")


def test_match_rejects_a_body_larger_than_the_limit(api):
    big = b"{" + b" " * (1 << 20) + b"}"
    assert_error(api.post("/v1/match", content=big, headers={"content-type": "application/json"}),
                 413, "body_too_large")

    def chunks():  # no Content-Length: the limit applies to the bytes received
        for _ in range(20):
            yield b" " * (64 << 10)

    assert_error(api.post("/v1/match", content=chunks(), headers=BIN), 413, "body_too_large")


def test_match_rejects_a_malformed_binary_body(api, good):
    body = encode_match({"character": "biped", "database": "quad", "fps": 30.0},
                        good.astype(np.float32))
    assert_error(api.post("/v1/match", content=b"XXXX" + body[4:], headers=BIN), 400, "bad_binary")
    assert_error(api.post("/v1/match", content=body[:-4], headers=BIN), 400, "bad_binary")
    assert_error(api.post("/v1/match", content=body[:6], headers=BIN), 400, "bad_binary")
    assert_error(api.post("/v1/match", content=body[:8] + b"{x" + body[10:], headers=BIN), 422,
                 "invalid_request")


def test_match_rejects_other_media_types(api, good):
    r = api.post("/v1/match", content=b"hello", headers={"content-type": "text/plain"})
    assert_error(r, 415, "unsupported_media_type")


def test_match_rejects_malformed_json_and_missing_fields(api):
    assert_error(raw_json(api, "{not json"), 422, "invalid_request")
    assert_error(api.post("/v1/match", json={"character": "biped"}), 422, "invalid_request")
    assert_error(api.post("/v1/embed", json={"character": "biped"}), 422, "invalid_request")


def test_match_rejects_an_unknown_start_clip_or_frame(api, good):
    assert_error(api.post("/v1/match", json=match_body(good, start={"clip": "nope", "frame": 0})),
                 422, "unknown_clip")
    assert_error(api.post("/v1/match", json=match_body(good, start={"clip": 0, "frame": 1e8})),
                 422, "bad_frame")


def test_match_rejects_too_many_results(api, good):
    # above PHASEMATCH_MAX_K (default 10), and above the schema's hard cap of 100
    assert_error(api.post("/v1/match", json=match_body(good, k=11)), 422, "k_too_large")
    assert_error(api.post("/v1/match", json=match_body(good, k=101)), 422, "invalid_request")


def test_unknown_routes_answer_in_the_error_shape(api):
    assert_error(api.get("/v1/nothing"), 404, "not_found")
    assert_error(api.get("/v1/match"), 405, "method_not_allowed")


# ------------------------------------------------------------------ tokens


def forge(info: dict, secret: str = SECRET, **kw) -> str:
    fields = dict(bundle=info["bundle"], database="quad", character="biped", clip=0, frame=5.0,
                  issued=time.time())
    fields.update(kw)
    return TokenSigner(secret.encode(), 60.0).issue(Continuation(**fields))


def test_a_token_signed_with_the_server_secret_is_accepted(api, good, info):
    r = api.post("/v1/match", json=match_body(good, continuation=forge(info)))
    assert r.status_code == 200, r.text
    assert r.json()["results"][0]["cost"]["pose"] >= 0


def test_a_forged_token_is_refused(api, good, info):
    r = api.post("/v1/match", json=match_body(good, continuation=forge(info, secret="x" * 32)))
    assert_error(r, 400, "bad_token")


def test_a_tampered_token_is_refused(api, good, info):
    body, mac = forge(info).split(".")
    payload = json.loads(base64.urlsafe_b64decode(body + "=" * (-len(body) % 4)))
    payload["i"] = 1
    edited = base64.urlsafe_b64encode(json.dumps(payload).encode()).rstrip(b"=").decode()
    assert_error(api.post("/v1/match", json=match_body(good, continuation=f"{edited}.{mac}")),
                 400, "bad_token")


@pytest.mark.parametrize("token", ["", "abc", "a.b.c", "!!!.???", "e30.AAAA"])
def test_a_malformed_token_is_refused(api, good, token):
    assert_error(api.post("/v1/match", json=match_body(good, continuation=token)), 400, "bad_token")


def test_a_stale_token_is_refused(api, good, info):
    for token in (forge(info, issued=time.time() - 600), forge(info, bundle="0" * 64),
                  forge(info, database="biped"), forge(info, character="quad"),
                  forge(info, clip=10_000)):
        assert_error(api.post("/v1/match", json=match_body(good, continuation=token)), 400,
                     "bad_token")


def test_token_and_start_together_are_refused(api, good, info):
    r = api.post("/v1/match", json=match_body(good, continuation=forge(info),
                                              start={"clip": 0, "frame": 0}))
    assert_error(r, 422, "invalid_request")


# ------------------------------------------------------------------ schema fuzzing

schemathesis = pytest.importorskip("schemathesis")
from hypothesis import HealthCheck, Phase, settings
from schemathesis.checks import not_a_server_error


@pytest.fixture(scope="module")
def api_schema(server):
    return schemathesis.openapi.from_url(server.url + "/openapi.json").include(
        path_regex="^/v1/(match|embed|databases)$")


fuzz = schemathesis.pytest.from_fixture("api_schema")


@fuzz.parametrize()
@settings(max_examples=30, deadline=None, derandomize=True, database=None,
          phases=[Phase.explicit, Phase.generate], suppress_health_check=list(HealthCheck))
def test_no_client_input_produces_a_server_error(case):
    response = case.call(timeout=30)
    case.validate_response(response, checks=[not_a_server_error])
    if response.status_code >= 400:
        body = response.json()
        assert set(body) == {"error", "detail"}, body


# ------------------------------------------------------------------ the match thread


def test_the_match_queue_answers_the_requests_waiting_in_one_round_and_in_order():
    """Requests that arrive in one turn of the event loop, or while the thread is busy, are
    the thread's, those waiting answered in one round; a lone request with the thread
    idle is answered in the event loop's thread."""
    import asyncio

    from phasematch.server.matcher import MatchQueue

    first_parsed, release = threading.Event(), threading.Event()
    rounds = []

    def parse(kind, body):
        if body == b"0":
            first_parsed.set()
            release.wait(10)  # the others queue up meanwhile
        if body == b"bad":
            raise ValueError("refused")
        return int(body)

    def answer_batch(items):
        rounds.append((threading.current_thread().name, list(items)))
        return [RuntimeError("odd") if i % 2 else {"n": i} for i in items]

    async def main():
        q = MatchQueue(parse, answer_batch, max_batch=8)
        try:
            head = [asyncio.ensure_future(q.submit("k", b)) for b in (b"0", b"6")]
            await asyncio.to_thread(first_parsed.wait, 10)
            rest = [asyncio.ensure_future(q.submit("k", b)) for b in (b"1", b"bad", b"2")]
            await asyncio.sleep(0.05)
            rest.append(asyncio.ensure_future(q.submit("k", b"4")))  # a lone one, thread busy
            await asyncio.sleep(0.05)  # all four are queued before the first round ends
            release.set()
            out = await asyncio.gather(*head, *rest, return_exceptions=True)
            return out, await q.submit("k", b"8")  # alone, the thread idle
        finally:
            q.close()

    out, lone = asyncio.run(main())
    thread, loop = "phasematch-match", threading.current_thread().name
    # one round for everything that waited; "bad" never got there
    assert rounds == [(thread, [0, 6]), (thread, [1, 2, 4]), (loop, [8])]
    assert out[0] == {"n": 0} and out[1] == {"n": 6} and out[4] == {"n": 2}
    assert out[5] == {"n": 4} and lone == {"n": 8}
    assert isinstance(out[2], RuntimeError) and str(out[2]) == "odd"
    assert isinstance(out[3], ValueError) and str(out[3]) == "refused"


def test_a_round_holds_at_most_max_batch_requests():
    """Rounds of at most max_batch (4): what does not fit is the next round's, in order."""
    import asyncio

    from phasematch.server.matcher import MatchQueue

    rounds, release = [], threading.Event()

    def answer_batch(items):
        rounds.append(list(items))
        if len(rounds) == 1:
            release.wait(10)  # the next two turns queue up meanwhile
        return [{"n": i} for i in items]

    async def main():
        q = MatchQueue(lambda kind, body: int(body), answer_batch, max_batch=4)
        try:
            def turn(*ns):
                return [asyncio.ensure_future(q.submit("k", str(n).encode())) for n in ns]
            first = turn(0, 1)
            await asyncio.sleep(0.05)
            later = turn(2, 3, 4)
            await asyncio.sleep(0.05)
            later += turn(5, 6, 7)
            await asyncio.sleep(0.05)
            release.set()
            return await asyncio.gather(*first, *later)
        finally:
            q.close()

    out = asyncio.run(main())
    assert rounds == [[0, 1], [2, 3, 4, 5], [6, 7]]
    assert [o["n"] for o in out] == list(range(8))


def test_a_round_waits_for_the_rest_of_the_last_rounds_burst(monkeypatch):
    """The clients of a round of three come back together: a round that starts with two
    waits (a gap at a time) for the third; one whose burst stops coming starts after a
    gap with what it has."""
    import asyncio

    from phasematch.server import matcher

    monkeypatch.setattr(matcher, "COALESCE_GAP_S", 0.3)  # coarse: the test sleeps 0.05 s
    monkeypatch.setattr(matcher, "COALESCE_MAX_S", 5.0)
    rounds = []

    def answer_batch(items):
        rounds.append(list(items))
        return [{"n": i} for i in items]

    async def main():
        q = matcher.MatchQueue(lambda kind, body: int(body), answer_batch, max_batch=8)
        try:
            async def burst(*bodies, pause=0.0):
                await asyncio.sleep(pause)
                return await asyncio.gather(*(q.submit("k", b) for b in bodies))
            await burst(b"1", b"2", b"3")  # one turn: the thread's, no round before it
            # two in one turn, the third 0.05 s later: one round of three
            await asyncio.gather(burst(b"4", b"5"), burst(b"6", pause=0.05))
            # then two that nobody follows: a round of two, one gap later
            t0 = asyncio.get_running_loop().time()
            await burst(b"7", b"8")
            return asyncio.get_running_loop().time() - t0
        finally:
            q.close()

    waited = asyncio.run(main())
    assert rounds == [[1, 2, 3], [4, 5, 6], [7, 8]]
    assert 0.25 < waited < 2.0  # one gap, not the deadline


def test_the_match_thread_searches_with_the_configured_faiss_and_blas_threads(tmp_path, monkeypatch):
    """OpenMP keeps its thread count per thread: the match thread must set it itself (left
    unset, every search ran a team of one thread per core that spun between searches); and
    numpy's BLAS count (one for the process) follows it."""
    import asyncio

    import faiss
    from threadpoolctl import threadpool_info, threadpool_limits

    from phasematch.server import service
    from phasematch.server.metrics import Metrics
    from phasematch.server.routes import match
    from phasematch.server.settings import Settings
    from phasematch.server.state import ServerState

    def blas_threads():
        return {pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"}

    seen = []  # no bundle: parsing and matching stand in, only the thread is under test
    monkeypatch.setattr(match, "parse", lambda state, kind, body: body)
    monkeypatch.setattr(service, "match_batch", lambda state, items: [
        seen.append((faiss.omp_get_max_threads(), blas_threads())) or {} for _ in items])
    state = ServerState(Settings(bundle=str(tmp_path), threads=3), Metrics())

    async def main():
        try:
            queue = match.matcher(state)
            await asyncio.gather(queue.submit("k", b""), queue.submit("k", b""))
            await queue.submit("k", b"")  # alone: answered in the event loop's thread
        finally:
            state.close()

    before, omp_before = blas_threads(), faiss.omp_get_max_threads()
    try:
        asyncio.run(main())
    finally:  # numpy's BLAS count is the process's: give the other tests theirs back
        threadpool_limits(max(before, default=None), user_api="blas")
        faiss.omp_set_num_threads(omp_before)  # and this thread's OpenMP count
    # numpy's BLAS too (one count for the process): OpenBLAS split a round's products
    # over every core, its worker spinning on the core the event loop needs
    assert seen == [(3, {3})] * 3


# ------------------------------------------------------------------ the docs page


def test_the_docs_page_renders_with_no_request_leaving_the_server(server):
    """/docs is Swagger UI from the fastapi-offline package: every file it loads comes
    from the server itself (a CDN would leave it blank offline)."""
    from browser import chromium

    with chromium() as browser:
        page = browser.new_page()
        requested, failed, errors = [], [], []
        page.on("request", lambda r: requested.append(r.url))
        page.on("requestfailed", lambda r: failed.append(r.url))
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.goto(server.url + "/docs")
        page.wait_for_selector(".swagger-ui .info .title", timeout=30_000)
        assert "phasematch" in page.inner_text(".swagger-ui .info .title")
        assert page.locator(".opblock").count() >= 5  # the operations, read from /openapi.json
    assert requested and all(u.startswith(server.url) for u in requested), requested
    assert not failed and not errors, (failed, errors)


@pytest.fixture(scope="module")
def narrow_bundle(server_bundles, tmp_path_factory) -> Path:
    """The test bundle reindexed with one quadruped clip and a frequency-ratio cap of 1.001:
    most biped windows then have no quadruped window within the ratio."""
    from phasematch.database_builder.build import assemble_bundle
    from phasematch.matching import MatchConfig

    root = tmp_path_factory.mktemp("narrow")
    quad = min(p for p in Path(server_bundles["biped"]).parent.glob("quadruped/*.bvh")
               if "mirror" not in p.name)
    (root / "quad").mkdir()
    for p in quad.parent.glob(quad.stem + "*"):  # the clip and its ground truth
        (root / "quad" / p.name).symlink_to(p)
    out = root / "bundle"
    assemble_bundle(out, {"biped": str(server_bundles["biped"]), "quad": str(root / "quad")},
                    source_bundle=server_bundles["bundle"],
                    match_config=MatchConfig(max_frequency_ratio=1.001), log=lambda m: None)
    return out


def test_a_window_out_of_every_ratio_is_answered_widened_by_engine_and_server(
        narrow_bundle, server_logs, biped_positions):
    """The matcher never comes back empty: the engine and a real server answer the least-cost
    window without the ratio filter, flagged with the ratio it needed (JSON and binary)."""
    from phasematch.engine import Engine

    engine = Engine(narrow_bundle)
    found = None
    for end in range(30, len(biped_positions), 7):
        answer = engine.match("biped", "quad", window(biped_positions, end), 30.0)
        (best,) = answer.results
        if best.widened:
            found = end, best
            break
        assert best.widened_ratio is None
    assert found is not None, "no biped window out of every quadruped window's ratio"
    end, best = found
    assert best.widened_ratio > 1.001
    from phasematch.clients.replay import EngineMatcher, run_replay, target_from_engine

    for online in (False, True):  # the replay's offline and online matchers: no crash, flagged
        matcher = EngineMatcher(engine, "biped", "quad", biped_positions[:150], 30.0, online=online)
        _, segments = run_replay(matcher, *target_from_engine(engine, "quad"), 150, 30.0)
        assert any(seg.widened and seg.widened_ratio > 1.001 for seg in segments)
    with run_server(narrow_bundle, server_logs) as s, s.client() as c:
        r = c.post("/v1/match", json=match_body(window(biped_positions, end)))
        assert r.status_code == 200, r.text
        (got,) = r.json()["results"]
        body = encode_match({"character": "biped", "database": "quad", "fps": 30.0},
                            window(biped_positions, end))
        binary = c.post("/v1/match", content=body, headers=BIN)
        assert binary.status_code == 200, binary.text
    for answer in (got, binary.json()["results"][0]):
        assert answer["widened"] is True
        # the binary body carries float32 positions (JSON the float64 ones): its query's
        # frequency, so the ratio, differs in the fifth digit (2e-5 with today's test model)
        assert answer["widened_ratio"] == pytest.approx(best.widened_ratio, rel=1e-4)
        assert answer["clip_index"] == best.clip_index
        assert answer["frame"] == pytest.approx(best.frame)


def test_match_takes_tags_and_several_databases(api, good):
    """Database controls on the wire: a tag the database lacks is a 422 naming it; several
    databases answer the best of them, each result naming its database, and the token
    continues in that database."""
    assert_error(api.post("/v1/match", json=match_body(good, tags=["sit"])), 422, "unknown_tag",
                 "database 'quad': unknown tag 'sit' (this database's tags: none)")
    r = api.post("/v1/match", json=match_body(good, databases=["biped"], k=3))
    assert r.status_code == 200, r.text
    results = r.json()["results"]
    assert {x["database"] for x in results} <= {"quad", "biped"}
    assert all(set(x) >= {"database", "tags", "mirrored", "continued"} for x in results)
    costs = [x["cost"]["total"] for x in results]
    assert costs == sorted(costs)
    one = api.post("/v1/match", json=match_body(good, databases=["biped"])).json()
    here = one["results"][0]["database"]
    again = api.post("/v1/match", json=match_body(good, database=here,
                                                  continuation=one["continuation"]))
    assert again.status_code == 200, again.text
    # this bundle has the paper's unbounded pose term: a start cannot be weighed elsewhere
    assert_error(api.post("/v1/match", json=match_body(
        good, database=here, databases=["quad", "biped"], continuation=one["continuation"])),
        422, "unbounded_pose")
    assert_error(api.post("/v1/match", json=match_body(good, databases=["cat"])), 422,
                 "unknown_database")
