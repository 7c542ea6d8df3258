"""The OpenAPI schema tells the truth: `schemathesis run URL/openapi.json --checks all`, the
command a user runs, passes against a live server (bounded examples, fixed seed), with the
repository's schemathesis.toml. And the live schema states the loaded bundle's values."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import httpx
import pytest

pytest.importorskip("schemathesis")
pytest_plugins = ["server_fixtures"]  # server

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = 20  # per operation; the long runs: the same command with -n 200


def test_the_live_schema_names_the_bundle_characters_databases_and_limits(server):
    schema = httpx.get(server.url + "/openapi.json", timeout=30).json()
    info = httpx.get(server.url + "/v1/databases", timeout=30).json()
    components = schema["components"]["schemas"]
    match = components["MatchRequest"]
    assert match["properties"]["character"]["enum"] == list(info["characters"])
    assert match["properties"]["database"]["enum"] == list(info["databases"])
    branches = {b["properties"]["character"]["const"]: b["properties"]
                for b in match["allOf"][0]["anyOf"]}
    for name, ch in info["characters"].items():
        joints = branches[name]["positions"]["items"]
        assert joints["minItems"] == joints["maxItems"] == len(ch["joints"])
        assert branches[name]["fps"] == {"minimum": ch["fps"] / 2, "maximum": ch["fps"] * 4}
    # the tags a request may name: per database its own, with `databases` any database's
    assert match["properties"]["databases"]["items"] == {"enum": list(info["databases"])}
    tag_branches = match["allOf"][2]["anyOf"]
    assert len(tag_branches) == 2 * len(info["databases"])
    for branch in tag_branches:
        props = branch["properties"]
        own = info["databases"][props["database"]["const"]]["tags"]
        if props["databases"].get("maxItems") == 0:
            want = ({"type": "array", "items": {"enum": sorted(own)}} if own
                    else {"type": "array", "maxItems": 0})
            assert props["tags"] == props["exclude_tags"] == want
    # every error is the {error, detail} shape; FastAPI's own error schema is gone
    assert "HTTPValidationError" not in components and "Error" in components
    for item in schema["paths"].values():
        for op in item.values():
            for status, response in op["responses"].items():
                if status[0] in "45":
                    assert response["content"]["application/json"]["schema"] == {
                        "$ref": "#/components/schemas/Error"}, (op["summary"], status)
            if "requestBody" in op:
                assert {"400", "413", "422"} <= set(op["responses"]), op["summary"]


def test_schemathesis_with_every_check_passes_against_a_live_server(server, tmp_path):
    # the repository's schemathesis.toml, run from a temporary folder: schemathesis keeps
    # a cache (.schemathesis/) in the folder it runs in
    cmd = [sys.executable, "-m", "schemathesis.cli", "--config-file", str(REPO / "schemathesis.toml"),
           "run", server.url + "/openapi.json",
           "--checks", "all", "--max-examples", str(EXAMPLES), "--seed", "1", "--no-color",
           "--request-timeout", "30"]
    run = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=600,
                         check=False)
    report = run.stdout + run.stderr
    (tmp_path / "schemathesis.log").write_text(report)
    assert run.returncode == 0, report[-6000:]
    assert " passed" in report and "failure" not in report.split("SUMMARY")[-1].lower(), \
        report[-3000:]


def test_the_live_schema_names_each_databases_tags(annotated_bundle):
    """With tags in a database, `tags` and `exclude_tags` may name its own alone; with
    `databases`, any searched database's (here the biped's are none)."""
    from phasematch.engine import Engine
    from phasematch.server.openapi import declare_bundle, declare_errors
    from phasematch.server.state import Loaded

    sys.path.insert(0, str(REPO / "scripts"))
    from export_openapi import openapi_schema

    engine = Engine(annotated_bundle)  # (not state.load: it sets this process's thread counts)
    clip_ids = {name: {c.name: i for i, c in reversed(list(enumerate(db.clips)))}
                for name, db in engine.databases.items()}
    loaded = Loaded(engine=engine, path=annotated_bundle, clip_ids=clip_ids, probes={})
    schema = declare_bundle(declare_errors(openapi_schema()), loaded, max_k=10)
    branches = schema["components"]["schemas"]["MatchRequest"]["allOf"][2]["anyOf"]
    by = {(b["properties"]["database"]["const"], b["properties"]["databases"].get("maxItems") == 0):
          b["properties"] for b in branches}
    quad = {"type": "array", "items": {"enum": ["starts_idle", "starts_walking"]}}
    assert by["quad", True]["tags"] == by["quad", True]["exclude_tags"] == quad
    assert by["biped", True]["tags"] == {"type": "array", "maxItems": 0}
    assert by["biped", False]["tags"] == by["quad", False]["tags"] == quad
