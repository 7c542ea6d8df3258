"""Fixtures of the server tests: bundles and real uvicorn processes on 127.0.0.1.

Imported by tests/test_server.py (`pytest_plugins` style, no conftest edits). Every server
is started with `python -m phasematch.cli serve` and always terminated.
Set PHASEMATCH_TEST_SERVER_BUNDLES=DIR (holding `bundle`, `bundle2`, `biped`) to reuse
bundles built earlier instead of training one (development only).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import httpx
import pytest

SECRET = "server-tests-secret-0123456789abcdef"
ADMIN = "server-tests-admin-0123456789abcdef"
START_TIMEOUT_S = 90.0  # a loaded 2-core machine; never asserted on


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    def __init__(self, proc: subprocess.Popen, port: int, log: Path):
        self.proc, self.port, self.log = proc, port, log
        self.url = f"http://127.0.0.1:{port}"

    def client(self, **kw) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=30.0, **kw)


@contextmanager
def run_server(bundle: Path, log_dir: Path, *, secret: str | None = SECRET,
               admin: str | None = ADMIN, workers: int = 1, extra_env: dict | None = None,
               port: int | None = None):
    port = port or free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("PHASEMATCH_")}
    env["PHASEMATCH_THREADS"] = "1"
    if secret:
        env["PHASEMATCH_SECRET"] = secret
    if admin:
        env["PHASEMATCH_ADMIN_TOKEN"] = admin
    env.update(extra_env or {})
    log = log_dir / f"server-{port}.log"
    cmd = [sys.executable, "-m", "phasematch.cli", "serve", str(bundle), "--host", "127.0.0.1",
           "--port", str(port), "--log-level", "warning"]
    if workers > 1:
        cmd += ["--workers", str(workers)]
    with open(log, "wb") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env)
    server = Server(proc, port, log)
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"server exited with {proc.returncode}:\n{log.read_text()}")
            try:
                if httpx.get(server.url + "/readyz", timeout=2.0).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"server not ready after {START_TIMEOUT_S} s:\n{log.read_text()}")
            time.sleep(0.1)
        yield server
    finally:
        stop(proc)


def stop(proc: subprocess.Popen) -> None:
    """Terminate a test's server process, killing it if it does not exit in 15 s."""
    proc.terminate()
    try:
        proc.wait(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=15)


@pytest.fixture(scope="session")
def server_bundles(request, tmp_path_factory) -> dict[str, Path]:
    """Two published bundles of the same synthetic characters with different hashes
    (`bundle2` is a reindex of `bundle` with another frequency weight), plus the BVH folder."""
    cached = os.environ.get("PHASEMATCH_TEST_SERVER_BUNDLES")
    if cached:
        root = Path(cached)
        return {"bundle": root / "bundle", "bundle2": root / "bundle2", "biped": root / "biped"}
    from phasematch.database_builder.build import assemble_bundle
    from phasematch.matching import MatchConfig

    bundle = request.getfixturevalue("tiny_bundle")
    synth = request.getfixturevalue("synth_dirs")
    out = tmp_path_factory.mktemp("server-bundles") / "bundle2"
    assemble_bundle(out, {"biped": str(synth["biped"]), "quad": str(synth["quadruped"])},
                    source_bundle=bundle, match_config=MatchConfig(lambda_frequency=1.1),
                    log=lambda m: None)
    return {"bundle": bundle, "bundle2": out, "biped": synth["biped"]}


@pytest.fixture(scope="session")
def bundles(request) -> dict[str, Path]:
    """The tiny bundle and its biped clips, without server_bundles' second bundle
    (PHASEMATCH_TEST_SERVER_BUNDLES=DIR reuses a `bundle` and `biped` built earlier)."""
    cached = os.environ.get("PHASEMATCH_TEST_SERVER_BUNDLES")
    if cached:
        return {"bundle": Path(cached) / "bundle", "biped": Path(cached) / "biped"}
    return {"bundle": request.getfixturevalue("tiny_bundle"),
            "biped": request.getfixturevalue("synth_dirs")["biped"]}


@pytest.fixture(scope="session")
def server_logs(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("server-logs")


@pytest.fixture(scope="module")
def server(server_bundles, server_logs):
    """One worker serving `bundle`, with the shared test secret and admin token."""
    with run_server(server_bundles["bundle"], server_logs) as s:
        yield s


@pytest.fixture(scope="module")
def api(server):
    with server.client() as c:
        yield c
