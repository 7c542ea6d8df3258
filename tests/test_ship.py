"""What ships: the demo's steps, the Dockerfile, the scripts its RUN steps call."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

from phasematch.engine import Engine

REPO = Path(__file__).resolve().parents[1]


def test_demo_steps_build_a_servable_bundle(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "phasematch.cli", "demo", "--out", str(tmp_path), "--no-serve",
         "--steps", "80", "--minutes", "2", "--clips", "3", "--quiet"],
        capture_output=True, check=False, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "curl" in result.stdout and "/docs" in result.stdout and "phasematch replay" in result.stdout
    engine = Engine(tmp_path / "bundle")
    assert set(engine.databases) == {"biped", "quadruped"}


def _stages(text: str) -> dict[str, list[str]]:
    stages, current = {}, None
    for line in text.splitlines():
        m = re.match(r"FROM\s+\S+\s+AS\s+(\w+)", line, re.IGNORECASE)
        if m:
            current = m.group(1)
            stages[current] = []
        elif current and line.strip() and not line.lstrip().startswith("#"):
            stages[current].append(line.strip())
    return stages


def test_dockerfile_has_build_and_runtime_stages():
    stages = _stages((REPO / "Dockerfile").read_text())
    assert set(stages) == {"build", "runtime"}
    build, runtime = stages["build"], stages["runtime"]
    assert any("install.sh build" in s for s in build)
    assert any("install.sh server" in s for s in runtime)
    assert not any("install.sh build" in s for s in runtime)  # no torch at run time
    user = [s for s in runtime if s.startswith("USER")]
    assert user and user[-1] != "USER root"
    assert any(s.startswith("HEALTHCHECK") for s in runtime)
    assert any("healthcheck.py" in s for s in runtime)
    entry = [s for s in runtime if s.startswith("ENTRYPOINT")]
    assert entry == ['ENTRYPOINT ["phasematch", "serve", "/bundle"]']


def test_every_run_step_calls_a_script_of_the_repo():
    text = (REPO / "Dockerfile").read_text()
    runs = [line.strip()[4:] for line in text.splitlines() if line.strip().startswith("RUN ")]
    assert runs
    for run in runs:
        scripts = re.findall(r"scripts/[\w./-]+", run)
        assert scripts or run.startswith(("useradd", "mkdir")), run
        for script in scripts:
            assert (REPO / script).is_file(), script




def test_every_library_the_package_imports_is_in_an_extra_that_installs_it():
    """The build extra installs every command (evaluate's Spearman needs scipy), the server
    extra the serving path: each third-party module imported anywhere in src/phasematch
    (inside functions too) belongs to a distribution that the base or the build extra
    (which includes the server's) lists; the serving subpackages need only the server's."""
    import ast
    import tomllib
    from importlib.metadata import packages_distributions

    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]

    def names(requirements) -> set[str]:
        return {re.split(r"[\[<>=!~; ]", r, maxsplit=1)[0].lower().replace("_", "-")
                for r in requirements if not r.startswith("phasematch")}

    extras = project["optional-dependencies"]
    server = names(project["dependencies"]) | names(extras["server"])
    build = server | names(extras["build"])
    dists = {module: {d.lower().replace("_", "-") for d in found}
             for module, found in packages_distributions().items()}
    stdlib = sys.stdlib_module_names
    serving = ("server", "runtime", "engine", "matching", "motion", "clients")
    missing = []
    for path in sorted((REPO / "src" / "phasematch").rglob("*.py")):
        part = path.relative_to(REPO / "src" / "phasematch").parts[0]
        allowed = server if part in serving else build
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                modules = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                modules = [node.module]
            else:
                continue
            for module in modules:
                top = module.split(".")[0]
                if top in stdlib or top == "phasematch":
                    continue
                if not dists.get(top, {top}) & allowed:
                    missing.append(f"{path.relative_to(REPO)}:{node.lineno} imports {top}")
    assert not missing, missing
