"""The browser viewer (/viewer/) in a real browser, and the motion endpoints it plays from.

Playwright (the dev extra) drives Debian's Chromium (/usr/bin/chromium, headless) against a
real `phasematch serve` on a free 127.0.0.1 port with the tiny synthetic bundle; the server
is always stopped. Browser tests skip, saying why, where Chromium or Playwright is absent.
Waits are capped (a loaded 2-core machine), never asserted on.
"""

from __future__ import annotations

import itertools
import json
import os
import struct
import subprocess
import sys

import httpx
import numpy as np
import pytest
from browser import chromium
from server_fixtures import free_port, run_server

from phasematch.motion import read_bvh
from phasematch.wire import MEDIA_TYPE, decode_motion

pytest_plugins = ["server_fixtures"]  # bundles
WAIT_MS = 120_000


@pytest.fixture(scope="module")
def server(bundles, tmp_path_factory):
    with run_server(bundles["bundle"], tmp_path_factory.mktemp("viewer-server-logs")) as s:
        yield s


@pytest.fixture(scope="module")
def browser():
    with chromium() as b:
        yield b


class Page:
    """A fresh page that records console errors, page errors, failed requests, error
    statuses and the /v1/match exchanges."""

    def __init__(self, browser, server):
        self.page = browser.new_page(viewport={"width": 1340, "height": 1000})
        self.url = server.url
        self.errors, self.failed, self.matches = [], [], []
        self.page.on("console", lambda m: m.type == "error" and self.errors.append(m.text))
        self.page.on("pageerror", lambda e: self.errors.append(str(e)))
        self.page.on("requestfailed", lambda r: self.failed.append(f"{r.url}: {r.failure}"))
        self.page.on("response", self._response)

    def _response(self, response):
        if response.status >= 400:
            self.failed.append(f"{response.url}: {response.status}")
        if response.url.endswith("/v1/match"):
            self.matches.append(response)  # bodies are read later, outside the event handler

    def open(self, query: str = "autoplay=0"):
        self.page.goto(f"{self.url}/viewer/?{query}")
        return self

    def wait_matches(self, n: int):
        self.page.wait_for_function(f"window.phasematchViewer && window.phasematchViewer.matches >= {n}",
                                    timeout=WAIT_MS)

    def message(self) -> str:
        self.page.wait_for_selector("#message:not([hidden])", timeout=WAIT_MS)
        return self.page.inner_text("#message")

    def close(self):
        self.page.close()


@pytest.fixture
def page(browser, server):
    p = Page(browser, server)
    yield p
    p.close()


def match_header(body: bytes) -> dict:
    """The JSON header of a binary /v1/match body (PMB1, length, header, floats)."""
    magic, n = struct.unpack_from("<4sI", body)
    assert magic == b"PMB1"
    return json.loads(body[8:8 + n])


# ------------------------------------------------------------------ the page


def test_viewer_loads_with_no_console_errors_and_no_failed_requests(page):
    page.open().wait_matches(1)
    assert page.errors == [] and page.failed == []
    assert page.page.is_hidden("#message")
    assert "biped" in page.page.inner_text("#source-caption")
    assert page.page.eval_on_selector_all("#target option", "os => os.map(o => o.value)") == ["biped", "quad"]
    assert page.page.input_value("#target") == "quad"  # another character than the source


def test_play_streams_windows_with_the_previous_token_and_the_target_moves(page):
    page.open().wait_matches(1)
    before = page.page.locator("#target-canvas").screenshot()
    page.page.click("#play")
    page.wait_matches(6)
    page.page.click("#play")  # pause
    after = page.page.locator("#target-canvas").screenshot()
    assert before != after
    exchanges = [(match_header(r.request.post_data_buffer), r.json()) for r in page.matches]
    assert len(exchanges) >= 6
    assert all(r.request.headers["content-type"] == MEDIA_TYPE for r in page.matches)
    assert exchanges[0][0]["continuation"] is None  # the first window of the stream
    for (_, previous), (sent, _) in itertools.pairwise(exchanges):
        assert sent["continuation"] == previous["continuation"] is not None
    assert all(h["character"] == "biped" and h["database"] == "quad" for h, _ in exchanges)
    assert page.errors == [] and page.failed == []


@pytest.mark.parametrize(("where", "problem"), [
    ("frames", "declares 369 frames but holds"),
    ("hierarchy", "ends before the MOTION section"),
])
def test_a_truncated_bvh_shows_an_error_naming_the_problem(page, bundles, tmp_path, where, problem):
    source = min(bundles["biped"].glob("*.bvh"))
    text = source.read_text()
    assert read_bvh(source).n_frames == 369
    # mid-line inside the frames; at a line's end inside the hierarchy (mid-line there reads
    # as a bad keyword, e.g. unknown channel "Yrota", which the page says instead)
    end = int(len(text) * 0.6) if where == "frames" else text.rindex("\n", 0, text.index("MOTION") // 2)
    bad = tmp_path / "cut.bvh"
    bad.write_text(text[:end])
    page.open().wait_matches(1)
    page.page.set_input_files("#bvh-file", str(bad))
    message = page.message()
    assert "cut.bvh" in message and problem in message and "truncated" in message
    assert page.errors == []


def test_a_bvh_file_of_no_character_of_the_bundle_is_refused_by_name(page, bundles, tmp_path):
    source = min(bundles["biped"].glob("*.bvh"))
    other = tmp_path / "other.bvh"
    other.write_text(source.read_text().replace("JOINT Spine", "JOINT Backbone", 1))
    page.open().wait_matches(1)
    page.page.set_input_files("#bvh-file", str(other))
    message = page.message()
    assert "other.bvh" in message and "match no character" in message and "biped: 21 joints" in message
    assert "biped" in page.page.inner_text("#source-caption")  # the clip before it stays


def test_a_bvh_file_plays_with_the_positions_python_computes(page, bundles):
    source = sorted(bundles["biped"].glob("*.bvh"))[1]
    page.open().wait_matches(1)
    page.page.set_input_files("#bvh-file", str(source))
    page.page.wait_for_function(f"window.phasematchViewer.source.name === {json.dumps(source.name)}",
                                timeout=WAIT_MS)
    got = np.array(page.page.evaluate("Array.from(window.phasematchViewer.source.raw)"))
    expected = read_bvh(source).global_positions()
    assert got.shape == (expected.size,)
    assert np.abs(got.reshape(expected.shape) - expected).max() < 1e-3 * np.abs(expected).max()
    page.wait_matches(2)  # streamed from the file now
    assert page.page.is_hidden("#message") and page.errors == []


def test_a_server_refusal_is_shown_on_the_page(page, bundles, tmp_path):
    """5 fps is outside what the biped accepts (15 to 120): the server's bad_fps, readable."""
    source = min(bundles["biped"].glob("*.bvh"))
    lines = source.read_text().splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith("Frame Time:"))
    lines[at] = "Frame Time: 0.2"
    slow = tmp_path / "slow.bvh"
    slow.write_text("\n".join(lines) + "\n")
    page.open().wait_matches(1)
    page.page.set_input_files("#bvh-file", str(slow))
    message = page.message()
    assert "422" in message and "bad_fps" in message
    assert page.page.inner_text("#play") == "Play"  # stopped, not spinning on the error


# ------------------------------------------------------------------ the motion endpoints


@pytest.fixture(scope="module")
def api(server):
    with server.client() as c:
        yield c


@pytest.mark.parametrize(("path", "status", "code"), [
    ("/v1/databases/nope/clips", 404, "unknown_database"),
    ("/v1/databases/nope/clips/0/motion", 404, "unknown_database"),
    ("/v1/databases/quad/clips/nope/motion", 404, "unknown_clip"),
    ("/v1/databases/quad/clips/999/motion", 404, "unknown_clip"),
    ("/v1/databases/quad/clips/0/motion?format=xml", 422, "invalid_request"),
    ("/v1/databases/quad/clips/0/motion?local=maybe", 422, "invalid_request"),
    (f"/v1/databases/quad/clips/{'x' * 257}/motion", 422, "invalid_request"),
])
def test_motion_endpoints_refuse_unknown_databases_and_clips(api, path, status, code):
    r = api.get(path)
    assert r.status_code == status
    body = r.json()
    assert set(body) == {"error", "detail"} and body["error"] == code and body["detail"]


def test_clips_lists_the_skeleton_and_every_clip(api):
    table = api.get("/v1/databases/quad/clips").json()
    info = api.get("/v1/databases").json()
    assert [c["name"] for c in table["clips"]] == info["databases"]["quad"]["clip_names"]
    assert [c["index"] for c in table["clips"]] == list(range(len(table["clips"])))
    assert sum(c["frames"] for c in table["clips"]) == table["frames"] == info["databases"]["quad"]["frames"]
    assert table["skeleton"]["names"] == info["characters"]["quad"]["joints"]
    assert len(table["skeleton"]["parents"]) == len(table["skeleton"]["names"])
    assert table["skeleton_info"]["feet"] and table["bundle"] == info["bundle"]


def test_motion_is_the_same_in_json_and_binary_by_name_or_index(api):
    table = api.get("/v1/databases/quad/clips").json()
    clip = table["clips"][1]
    as_json = api.get(f"/v1/databases/quad/clips/{clip['name']}/motion").json()
    by_accept = api.get("/v1/databases/quad/clips/1/motion", headers={"Accept": MEDIA_TYPE})
    by_query = api.get("/v1/databases/quad/clips/1/motion?format=binary")
    assert by_accept.headers["content-type"] == by_query.headers["content-type"] == MEDIA_TYPE
    assert by_accept.content == by_query.content
    header, arrays = decode_motion(by_query.content)
    assert (header["clip"], header["clip_index"], header["frames"]) == (clip["name"], 1, clip["frames"])
    assert header["joints"] == as_json["joints"] == table["skeleton"]["names"]
    J, L = len(header["joints"]), len(as_json["amplitude"][0])
    assert arrays["positions"].shape == (clip["frames"], J, 3)
    assert arrays["amplitude"].shape == (clip["frames"], L, 2)
    for name in ("positions", "phase", "frequency", "amplitude"):
        assert np.array_equal(arrays[name], np.asarray(as_json[name], dtype=np.float32)), name
    assert "rotations" not in arrays and as_json.get("rotations") is None
    _, local = decode_motion(api.get("/v1/databases/quad/clips/1/motion?format=binary&local=true").content)
    assert local["rotations"].shape == (clip["frames"], J, 4)
    assert np.allclose(np.linalg.norm(local["rotations"], axis=-1), 1, atol=1e-4)


def test_viewer_files_are_served_and_unknown_ones_refused(server):
    assert httpx.get(f"{server.url}/viewer/").text.count('type="module"') == 1
    r = httpx.get(f"{server.url}/viewer/main.js")
    assert r.status_code == 200 and "javascript" in r.headers["content-type"]
    r = httpx.get(f"{server.url}/viewer/nope.js")
    assert r.status_code == 404 and r.json()["error"] == "not_found"


def test_view_prints_the_viewer_url_once_the_bundle_is_ready(bundles):
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("PHASEMATCH_")}
    proc = subprocess.Popen([sys.executable, "-m", "phasematch.cli", "view", str(bundles["bundle"]),
                             "--port", str(port), "--no-browser", "--source", "biped"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env)
    try:
        line = proc.stdout.readline()  # blocks until the server announces it (or exits)
        assert line.strip() == f"viewer: http://127.0.0.1:{port}/viewer/?source=biped"
        r = httpx.get(line.split()[1], timeout=30)
        assert r.status_code == 200 and "main.js" in r.text
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_a_bvh_file_at_another_rate_plays_its_segments_at_the_characters_rate(page, bundles,
                                                                             tmp_path):
    """The server matches at the character's rate (30 fps): a 60 fps file spends two source
    frames per output frame of a segment."""
    from phasematch.motion import resample, write_bvh

    fast = tmp_path / "fast.bvh"
    write_bvh(resample(read_bvh(min(bundles["biped"].glob("*.bvh"))), 60.0), fast)
    page.open("autoplay=1").wait_matches(1)
    page.page.set_input_files("#bvh-file", str(fast))
    page.page.wait_for_function("window.phasematchViewer.source.name === 'fast.bvh' && "
                                "window.phasematchViewer.stream.segments.length >= 3", timeout=WAIT_MS)
    segments = page.page.evaluate("window.phasematchViewer.stream.segments.map("
                                  "s => [s.start, s.ratio, s.frames.length])")
    assert all(ratio == 2 for _, ratio, _ in segments)
    for (start, _, n), (following, _, _) in itertools.pairwise(segments):
        assert following == start + 2 * n
    assert page.page.is_hidden("#message") and page.errors == []
