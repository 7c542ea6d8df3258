"""The operations docs stay in step with the code: settings, metrics, routes, OpenAPI."""

from __future__ import annotations

import importlib.util
import json
import re
from pathlib import Path

import pytest

pytest.importorskip("fastapi")
pytest.importorskip("pydantic_settings")
pytest.importorskip("prometheus_client")

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"


def _read(name: str) -> str:
    return (DOCS / name).read_text()


def _export_script():
    spec = importlib.util.spec_from_file_location("export_openapi", ROOT / "scripts" / "export_openapi.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def live_openapi() -> dict:
    return _export_script().openapi_schema()  # the app is built, never started: no bundle


def test_every_setting_has_its_env_var_in_configuration_md():
    from phasematch.server.settings import Settings

    text = _read("configuration.md")
    prefix = Settings.model_config["env_prefix"]
    names = [prefix + name.upper() for name in Settings.model_fields]
    # and every PHASEMATCH_* name the settings module mentions (its docstring)
    source = (ROOT / "src" / "phasematch" / "server" / "settings.py").read_text()
    names += [n for n in re.findall(r"PHASEMATCH_[A-Z_]*[A-Z]", source)]
    missing = sorted({n for n in names if n not in text})
    assert not missing, f"docs/configuration.md does not mention {missing}"


def test_every_metric_is_in_metrics_md():
    from phasematch.server.metrics import Metrics

    text = _read("metrics.md")
    # collect() names counters without "_total" and info metrics without "_info"
    suffix = {"counter": "_total", "info": "_info"}
    names = {m.name + suffix.get(m.type, "") for m in Metrics().registry.collect()}
    assert len(names) >= 7
    missing = sorted(n for n in names if n not in text)
    assert not missing, f"docs/metrics.md does not mention {missing}"


def test_every_route_is_in_api_md(live_openapi):
    text = _read("api.md")
    missing = [p for p in live_openapi["paths"] if f"`{p}`" not in text]
    assert not missing, f"docs/api.md does not document {missing}"


def test_committed_openapi_matches_the_app(live_openapi):
    # Paths, methods and schema names only: the rest of the document varies with the
    # FastAPI/pydantic versions installed. Stale? Run: python scripts/export_openapi.py
    committed = json.loads(_read("openapi.json"))
    assert set(committed["paths"]) == set(live_openapi["paths"])
    for path, ops in live_openapi["paths"].items():
        assert set(committed["paths"][path]) == set(ops), path
    assert (set(committed["components"]["schemas"])
            == set(live_openapi["components"]["schemas"]))
