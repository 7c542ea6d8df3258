"""A real nginx in front of test replicas: docs/deploy/nginx.conf with the upstreams and the
listen address pointed at loopback ports, run in the foreground from a temporary prefix
(`nginx -p DIR -c DIR/nginx.conf`), always stopped. Skips where nginx is absent."""

from __future__ import annotations

import re
import shutil
import socket
import subprocess
import time
from contextlib import contextmanager
from pathlib import Path

import pytest
from server_fixtures import stop

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "docs" / "deploy" / "nginx.conf"
START_TIMEOUT_S = 30.0


def nginx_binary() -> str:
    found = shutil.which("nginx") or ("/usr/sbin/nginx" if Path("/usr/sbin/nginx").exists() else None)
    if found is None:
        pytest.skip("nginx is not installed (CI installs Debian's: .ci/run)")
    return found


def render(upstream_ports: list[int], port: int, prefix: Path) -> str:
    """The sample config for loopback: its replicas and listen address replaced, its pid,
    log and temporary files under `prefix`."""
    text = SAMPLE.read_text()
    servers = re.findall(r"^\s*server replica\d+:8000 ([^;]*);", text, flags=re.MULTILINE)
    assert servers, f"{SAMPLE}: no 'server replicaN:8000 ...;' lines"
    upstream = "".join(f"        server 127.0.0.1:{p} {servers[0]};\n" for p in upstream_ports)
    text = re.sub(r"(^\s*server replica\d+:8000 [^;]*;\n)+", upstream, text, flags=re.MULTILINE)
    text = text.replace("listen 8080;", f"listen 127.0.0.1:{port};")
    text = text.replace("worker_processes auto;", "worker_processes 1;")
    paths = "".join(f"    {kind}_temp_path {prefix / kind};\n"
                    for kind in ("client_body", "proxy", "fastcgi", "uwsgi", "scgi"))
    text = text.replace("http {\n", "http {\n" + paths, 1)
    return f"pid {prefix / 'nginx.pid'};\nerror_log {prefix / 'error.log'} warn;\n" + text


@contextmanager
def run_nginx(upstream_ports: list[int], prefix: Path):
    """nginx on a free loopback port; yields its base URL."""
    binary = nginx_binary()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    prefix.mkdir(parents=True, exist_ok=True)
    conf = prefix / "nginx.conf"
    conf.write_text(render(upstream_ports, port, prefix))
    test = subprocess.run([binary, "-t", "-p", str(prefix), "-c", str(conf)],
                          capture_output=True, text=True, check=False)
    assert test.returncode == 0, test.stderr
    proc = subprocess.Popen([binary, "-p", str(prefix), "-c", str(conf), "-g", "daemon off;"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            assert proc.poll() is None, (prefix / "error.log").read_text()
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                assert time.monotonic() < deadline, "nginx did not open its port"
                time.sleep(0.05)
        yield f"http://127.0.0.1:{port}"
    finally:
        stop(proc)
