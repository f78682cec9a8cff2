"""schemathesis against /openapi.json of a real server on loopback, without and with auth.

Bounded: a fixed seed, a few examples per operation and a time budget. The checks are the
issue's "0 x 5xx, responses match the schema": no server error, only documented status codes and
content types, bodies that validate against the documented schema. (Positive-data acceptance is
left out: cross-field rules such as credit_low <= credit_high cannot be said in JSON Schema.)
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import httpx
import jsonschema
import pytest

from coachlab.server.runner import ServerThread
from coachlab.server.settings import Settings

ADMIN = "schema-test-admin-token"
CHECKS = "not_a_server_error,status_code_conformance,content_type_conformance,"
CHECKS += "response_schema_conformance,ignored_auth"
#: Examples per operation and the time budget of one run [s] (the whole test stays < 2.5 min).
#: Fuzzing fills whatever budget it gets, so a tight one drops operations under load: at 40 s
#: and load 10 only 29 of 45 operations were reached.
MAX_EXAMPLES, MAX_TIME = 8, 60


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    settings = Settings(
        port=0,
        data_dir=tmp_path_factory.mktemp("data"),
        viser=False,
        admin_token=ADMIN,
        free_sessions="on",
        max_sessions=2000,
        reserved_study_sessions=0,
        max_free_sessions_per_client=2000,
        auth_failures_per_minute=1_000_000,
        max_experiment_rollouts=20,
        max_queued_experiments=4,
        experiment_workers=1,
    )
    srv = ServerThread(settings).start()
    yield srv
    srv.stop()


def schemathesis(srv, cwd: Path, *headers: str) -> subprocess.CompletedProcess[str]:
    exe = Path(sys.executable).with_name("schemathesis")
    args = [str(exe), "run", f"{srv.url}/openapi.json", "--checks", CHECKS]
    args += ["-n", str(MAX_EXAMPLES), "--max-time", str(MAX_TIME), "--seed", "11"]
    args += ["--workers", "1", "--request-timeout", "30", "--warnings", "off"]
    args += ["--generation-database", "none"]  # each run stands alone (no replayed crashes)
    for h in headers:
        args += ["-H", h]
    env = {**os.environ, "NO_COLOR": "1", "SCHEMATHESIS_HOOKS": ""}
    return subprocess.run(args, capture_output=True, text=True, timeout=240, env=env, cwd=cwd)


@pytest.mark.slow
@pytest.mark.reliability
@pytest.mark.parametrize("auth", [False, True], ids=["no-auth", "admin"])
def test_schemathesis_finds_no_server_error_and_no_schema_violation(
    server, auth, figures, tmp_path
):
    """schemathesis (examples, coverage, fuzzing, stateful phases; seed 11) against
    /openapi.json, without credentials and with the admin token: no 5xx, only documented
    status codes and content types, every body valid against its documented schema."""
    headers = [f"Authorization: Bearer {ADMIN}"] if auth else []
    run = schemathesis(server, tmp_path, *headers)
    out = run.stdout + run.stderr
    assert run.returncode == 0, out[-6000:]
    assert "Server error" not in out
    tested = [line for line in out.splitlines() if "Tested:" in line]
    assert tested and int(tested[0].split()[-1]) >= 30, out[-2000:]  # every operation ran
    cases = re.search(r"(\d+) generated", out)
    assert cases is not None, out[-2000:]
    figures(operations=int(tested[0].split()[-1]), cases=int(cases.group(1)), server_errors=0)


def resolve(node, spec):
    """The schema with every $ref replaced (for jsonschema without a registry)."""
    if isinstance(node, dict):
        if "$ref" in node:
            name = node["$ref"].rsplit("/", 1)[-1]
            return resolve(spec["components"]["schemas"][name], spec)
        return {k: resolve(v, spec) for k, v in node.items()}
    if isinstance(node, list):
        return [resolve(v, spec) for v in node]
    return node


def test_experiment_curves_answer_matches_its_documented_schema(server):
    auth = {"Authorization": f"Bearer {ADMIN}"}
    body = {"task": "cartpole", "agents": ["coach"], "runs": 1, "rollouts": 2}
    r = httpx.post(server.url + "/api/experiments", json=body, headers=auth, timeout=30)
    assert r.status_code == 201, r.text
    eid = r.json()["id"]
    deadline = time.monotonic() + 90
    while httpx.get(f"{server.url}/api/experiments/{eid}", headers=auth).json()["status"] != "done":
        assert time.monotonic() < deadline, "experiment did not finish"
        time.sleep(0.5)
    spec = httpx.get(server.url + "/openapi.json").json()
    op = spec["paths"]["/api/experiments/{experiment_id}/curves"]["get"]
    schema = resolve(op["responses"]["200"]["content"]["application/json"]["schema"], spec)
    jsonschema.Draft202012Validator.check_schema(schema)
    data = httpx.get(f"{server.url}/api/experiments/{eid}/curves", headers=auth).json()
    jsonschema.validate(data, schema, cls=jsonschema.Draft202012Validator)
    assert len(data["rows"]) == 2  # one run x two rollouts
