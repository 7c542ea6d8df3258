"""The docs stay in step with the code: settings, metrics, routes, OpenAPI, commands and flags."""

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
    # Paths, methods, schema names and their fields only: the rest of the document varies
    # with the FastAPI/pydantic versions installed. Stale? Run: python scripts/export_openapi.py
    committed = json.loads(_read("openapi.json"))
    assert set(committed["paths"]) == set(live_openapi["paths"])
    for path, ops in live_openapi["paths"].items():
        assert set(committed["paths"][path]) == set(ops), path
    assert (set(committed["components"]["schemas"])
            == set(live_openapi["components"]["schemas"]))
    for name, schema in live_openapi["components"]["schemas"].items():
        fields = set(committed["components"]["schemas"][name].get("properties", {}))
        assert fields == set(schema.get("properties", {})), name


# `phasematch CMD ...` as the docs write it: in a code block line (continued over lines
# ending in a backslash) or in one inline code span. Flags of other tools (pip, docker,
# torchrun, uvicorn, schemathesis, curl) sit before the `phasematch CMD`, after a pipe or
# on lines without one, so they are never checked.
INVOCATION = re.compile(r"(?<![\w.-])phasematch ([a-z][a-z-]*)\b(.*)")
FLAG = re.compile(r"(?<![\w-])--[a-z][a-z0-9-]*")
PIPELINE = re.compile(r"\s(?:\|\|?|&&|;)\s")


def _doc_files() -> list[Path]:
    return [ROOT / "README.md", *sorted(DOCS.glob("*.md"))]


def _code_pieces(text: str) -> list[str]:
    """The commands of the fenced code blocks (continuation lines joined, comments cut)
    and the inline code spans of the prose."""
    pieces, fenced, joined = [], False, ""
    for line in text.splitlines():
        if line.lstrip().startswith("```"):
            fenced = not fenced
            continue
        if fenced:
            joined += line.split(" #")[0]
            if joined.endswith("\\"):
                joined = joined[:-1]
                continue
            pieces.append(joined)
            joined = ""
        else:
            pieces += re.findall(r"`([^`]+)`", line)
    return pieces


def _table_rows(text: str) -> list[tuple[str, str]]:
    """(command, the rest of its row) for each table row whose first cell is a command,
    as configuration.md lists the options of each."""
    rows = []
    for line in text.splitlines():
        m = re.match(r"\|\s*`phasematch ([a-z][a-z-]*)[^`]*`\s*\|(.*)", line)
        if m:
            rows.append((m.group(1), m.group(2)))
    return rows


def _parser_options() -> dict[str, set[str]]:
    import argparse

    from phasematch.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return {name: {o for a in p._actions for o in a.option_strings}
            for name, p in sub.choices.items()}


def test_every_command_and_flag_the_docs_name_exists():
    options = _parser_options()
    wrong = []
    for path in _doc_files():
        text = path.read_text()
        uses = [(m.group(1), PIPELINE.split(m.group(2))[0])  # not the next command's flags
                for piece in _code_pieces(text) for m in INVOCATION.finditer(piece)]
        for command, rest in uses + _table_rows(text):
            if command not in options:
                wrong.append(f"{path.name}: phasematch {command}")
                continue
            wrong += [f"{path.name}: phasematch {command} {flag}"
                      for flag in FLAG.findall(rest) if flag not in options[command]]
    assert not wrong, f"the docs name commands or flags the CLI does not have: {sorted(set(wrong))}"


def test_the_readme_lists_every_command():
    text = (ROOT / "README.md").read_text()
    listed = {command for command, _ in _table_rows(text)}
    missing = sorted(set(_parser_options()) - listed)
    assert not missing, f"README.md's command table does not list {missing}"


def test_every_setting_describes_itself():
    from phasematch.server.settings import Settings

    bare = [name for name, field in Settings.model_fields.items() if not field.description]
    assert not bare, f"Settings fields without a description: {bare}"
