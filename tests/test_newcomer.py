"""A new user's first minutes: a fresh clone, the README's first command, then every
command it prints, as printed, from another folder and a shell with nothing activated.

The clone's ./.venv sees this environment's packages (a .pth file) instead of downloading
them again, so scripts/demo.sh's install step installs phasematch itself from the clone;
CI's own fresh ./.venv (.ci/run) covers the locked install.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import site
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from server_fixtures import free_port

REPO = Path(__file__).resolve().parents[1]
READY_TIMEOUT_S = 600.0  # install + train + build on a loaded 2-core machine; never asserted


def readme_commands() -> list[str]:
    """The README's first code block: the two commands."""
    block = re.search(r"```bash\n(.*?)```", (REPO / "README.md").read_text(), re.DOTALL)
    assert block, "README.md has no bash block"
    return [line for line in block.group(1).splitlines() if line.strip()]


def new_shell_env() -> dict[str, str]:
    """The environment of a new shell: no virtual environment active, none on PATH."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("VIRTUAL_ENV", "PYTHONPATH", "PYTHONHOME") and not k.startswith("PHASEMATCH_")}
    here = Path(sys.prefix)
    env["PATH"] = os.pathsep.join(p for p in env.get("PATH", "").split(os.pathsep)
                                  if p and not Path(p).resolve().is_relative_to(here.resolve()))
    return env


def packages_but_phasematch(view: Path) -> Path:
    """A folder of links to this environment's installed packages, phasematch left out (the
    clone installs its own; pip would take this one for the clone's)."""
    view.mkdir()
    for root in map(Path, site.getsitepackages()):
        for entry in root.iterdir():
            if "phasematch" not in entry.name and not (view / entry.name).exists():
                (view / entry.name).symlink_to(entry)
    return view


def test_the_readme_commands_are_the_demo_and_the_test_command_ci_runs():
    demo, tests = readme_commands()
    ci = (REPO / ".ci" / "run").read_text().splitlines()
    assert demo == "bash scripts/demo.sh"
    assert tests == ".venv/bin/python -m pytest -q" and tests in ci
    assert "scripts/install.sh build,dev --editable" in ci  # from requirements/lock.txt


@pytest.mark.skipif(not (REPO / ".git").exists(), reason="not a git checkout: nothing to clone")
@pytest.mark.skipif(shutil.which("curl") is None, reason="curl is missing")
def test_a_fresh_clone_runs_the_demo_and_every_command_it_prints(tmp_path):
    clone = tmp_path / "clone"
    subprocess.run(["git", "clone", "--quiet", str(REPO), str(clone)], check=True)
    venv = clone / ".venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    inner = next((venv / "lib").glob("python3*/site-packages"))
    (inner / "outer-environment.pth").write_text(f"{packages_but_phasematch(tmp_path / 'outer')}\n")

    port = free_port()
    demo = readme_commands()[0] + f" --minutes 0.2 --steps 60 --clips 4 --port {port}"
    log_path = tmp_path / "demo.log"
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(["bash", "-c", demo], cwd=clone, env=new_shell_env(),
                                stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + READY_TIMEOUT_S
        while True:
            assert proc.poll() is None, f"the demo exited with {proc.returncode}:\n{log_path.read_text()}"
            try:
                if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, (
                f"no server after {READY_TIMEOUT_S} s:\n{log_path.read_text()}")
            time.sleep(0.5)
        output = log_path.read_text()
        assert "\r" not in output, "progress bars wrote carriage returns into a log"
        block = output[output.index("\nready. "):].splitlines()[2:]
        block = [line.strip() for line in block[:block.index("")]]
        docs = [line.split(": ", 1)[1] for line in block if line.startswith("API docs:")]
        commands = [line for line in block if not line.startswith("API docs:")]
        viewer = [line.strip() for line in output.splitlines()
                  if line.strip().startswith("http") and "/viewer/" in line]
        assert len(commands) >= 4 and docs and viewer, output

        elsewhere = tmp_path / "elsewhere"
        elsewhere.mkdir()
        for command in commands:
            run = subprocess.run(["bash", "-c", command], cwd=elsewhere, env=new_shell_env(),
                                 capture_output=True, check=False, text=True, timeout=300)
            assert run.returncode == 0, f"{command}\n{run.stdout}\n{run.stderr}"
            assert "Traceback" not in run.stderr, f"{command}\n{run.stderr}"
            if "/v1/match" in command:
                assert json.loads(run.stdout)["results"], run.stdout
            if " replay " in command:
                out = Path(shlex.split(command)[shlex.split(command).index("--out") + 1])
                assert out.read_text().startswith("HIERARCHY")
        assert httpx.get(docs[0], timeout=10).status_code == 200
        assert httpx.get(viewer[0], timeout=10).status_code == 200
    finally:
        os.killpg(proc.pid, 15)
        proc.wait(timeout=30)
