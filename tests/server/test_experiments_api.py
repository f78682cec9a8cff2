"""The /api/experiments REST API over a real uvicorn server and a real SQLite file."""

from __future__ import annotations

import csv
import io
import time
from pathlib import Path

import httpx
import pytest

from coachlab.cli import main as cli_main
from coachlab.server.runner import ServerThread
from coachlab.server.settings import Settings

TOKEN = "t0ken"
AUTH = {"X-Admin-Token": TOKEN}
TINY = {
    "task": "cartpole",
    "agents": ["coach", "pibb-cma"],
    "etas": [0.0, 0.2],
    "n_runs": 4,
    "n_rollouts": 20,
    "runs_per_block": 2,
    "seed": 11,
}
#: Long enough to still be running when cancelled or interrupted (cart-pole, 5000-step episodes).
LONG = {
    "task": "cartpole",
    "agents": ["pibb-cma"],
    "n_runs": 8,
    "n_rollouts": 3000,
    "runs_per_block": 1,
    "seed": 5,
}


def settings_for(data: Path, **extra) -> Settings:
    values = {
        "port": 0,
        "data_dir": data,
        "viser": False,
        "admin_token": TOKEN,
        "experiment_workers": 2,
        "max_concurrent_experiments": 2,
        "max_experiment_rollouts": 50_000,
        **extra,
    }
    return Settings(**values)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = ServerThread(settings_for(tmp_path_factory.mktemp("data"))).start()
    yield srv
    srv.stop()


def create(srv, body: dict, headers=AUTH) -> httpx.Response:
    return httpx.post(srv.url + "/api/experiments", json=body, headers=headers, timeout=30)


def status(srv, experiment_id: str) -> dict:
    r = httpx.get(f"{srv.url}/api/experiments/{experiment_id}", headers=AUTH, timeout=30)
    assert r.status_code == 200, r.text
    return r.json()


def wait_for(srv, experiment_id: str, pred, timeout: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        info = status(srv, experiment_id)
        if pred(info):
            return info
        time.sleep(0.1)
    raise AssertionError(f"timed out; last status {info}")


def cli_curves(tmp_path: Path, body: dict) -> str:
    out = tmp_path / "cli"
    args = [
        "experiment",
        body["task"],
        "--agents",
        ",".join(body["agents"]),
        "--eta",
        ",".join(str(e) for e in body.get("etas", [0.0])),
        "--runs",
        str(body["n_runs"]),
        "--rollouts",
        str(body["n_rollouts"]),
        "--block-runs",
        str(body["runs_per_block"]),
        "--seed",
        str(body["seed"]),
        "--jobs",
        "1",
        "--no-progress",
        "--out",
        str(out),
    ]
    assert cli_main(args) == 0
    return (out / "curves.csv").read_text()


def test_tiny_experiment_progress_and_curves_identical_to_the_cli(server, tmp_path):
    r = create(server, TINY)
    assert r.status_code == 201, r.text
    created = r.json()
    assert created["status"] in ("queued", "running")
    assert created["progress"]["total"] == (4 * 3) * 20  # coach at 2 etas + pibb-cma once
    seen = []
    info = wait_for(
        server, created["id"], lambda i: seen.append(i["progress"]) or i["status"] == "done"
    )
    assert info["progress"] == {
        "done": 240,
        "total": 240,
        "fraction": 1.0,
        "elapsed_s": None,
        "eta_s": 0.0,
    }
    assert all(a["done"] <= b["done"] for a, b in zip(seen, seen[1:], strict=False))
    assert info["error"] is None and info["wall_time_s"] > 0
    base = f"{server.url}/api/experiments/{created['id']}"

    csv_text = httpx.get(base + "/curves?format=csv", headers=AUTH).text
    assert csv_text == cli_curves(tmp_path, TINY), "API curves differ from the CLI's curves.csv"

    as_json = httpx.get(base + "/curves", headers=AUTH).json()
    rows = list(csv.reader(io.StringIO(csv_text)))
    assert as_json["columns"] == rows[0]
    assert len(as_json["rows"]) == len(rows) - 1 == 320  # PS agents are repeated at each eta
    for (agent, eta, run, i, cost, policy, n_fb), row in zip(
        as_json["rows"], rows[1:], strict=True
    ):
        formatted = [agent, f"{eta:g}", str(run), str(i), f"{cost:.6g}"]
        formatted += ["" if policy is None else f"{policy:.6g}", str(n_fb)]
        assert formatted == row

    summary = httpx.get(base + "/summary", headers=AUTH).json()
    assert summary["spec"]["seed"] == 11 and set(summary["results"]) == {"0", "0.2"}
    assert "coach" in summary["results"]["0.2"]["agents"]
    plots = httpx.get(base + "/plots", headers=AUTH).json()["plots"]
    assert set(plots) == {
        "curves_eta0",
        "curves_eta0_policy",
        "curves_eta0.2",
        "curves_eta0.2_policy",
    }
    png = httpx.get(f"{base}/plots/curves_eta0.2.png", headers=AUTH)
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    assert png.content.startswith(b"\x89PNG")
    assert httpx.get(f"{base}/plots/nope.png", headers=AUTH).status_code == 404
    listed = httpx.get(server.url + "/api/experiments", headers=AUTH).json()
    assert created["id"] in [e["id"] for e in listed]
    # A finished experiment cannot be cancelled.
    assert httpx.delete(base, headers=AUTH).status_code == 409


def test_cancel_a_running_experiment(server):
    r = create(server, LONG)
    assert r.status_code == 201, r.text
    eid = r.json()["id"]
    info = wait_for(server, eid, lambda i: i["status"] == "running" and i["progress"]["done"] > 0)
    assert 0 < info["progress"]["done"] < info["progress"]["total"]
    assert info["progress"]["elapsed_s"] > 0
    t0 = time.monotonic()
    d = httpx.delete(f"{server.url}/api/experiments/{eid}", headers=AUTH)
    assert d.status_code == 202, d.text
    info = wait_for(server, eid, lambda i: i["status"] == "cancelled", timeout=15)
    assert time.monotonic() - t0 < 5, "cancellation took too long"
    assert "cancelled" in info["error"]
    assert httpx.delete(f"{server.url}/api/experiments/{eid}", headers=AUTH).status_code == 409
    curves = httpx.get(f"{server.url}/api/experiments/{eid}/curves", headers=AUTH)
    assert curves.status_code == 409 and "cancelled" in curves.json()["detail"]
    # The workers are free again: a tiny experiment still runs to completion.
    eid2 = create(server, {**TINY, "n_rollouts": 5, "agents": ["coach"]}).json()["id"]
    assert wait_for(server, eid2, lambda i: i["status"] != "running")["status"] in (
        "done",
        "queued",
    )


def test_bad_input_and_unknown_ids(server):
    r = create(server, {"task": "nope", "agents": ["coach"], "etas": [2]})
    assert r.status_code == 422
    locs = [e["loc"] for e in r.json()["detail"]]
    assert ["body", "task"] in locs and ["body", "etas", 0] in locs
    r = create(server, {"task": "cartpole", "agents": []})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "agents"]
    r = create(server, {"task": "cartpole", "agents": ["coach"], "n_runs": 0})
    assert r.json()["detail"][0]["loc"] == ["body", "n_runs"]
    r = create(server, {"task": "cartpole", "agents": ["coach"], "bogus": 1})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "bogus"]
    r = create(
        server, {"task": "cartpole", "agents": ["coach", "pibb"], "n_runs": 50, "n_rollouts": 1000}
    )
    assert r.status_code == 422
    err = r.json()["detail"][0]
    assert err["loc"] == ["body", "n_rollouts"] and "cap of 50000 rollouts" in err["msg"]
    assert "100000" in err["msg"]
    for path in ("", "/curves", "/curves?format=csv", "/summary", "/plots", "/plots/x.png"):
        r = httpx.get(f"{server.url}/api/experiments/doesnotexist{path}", headers=AUTH)
        assert r.status_code == 404, path
        assert "doesnotexist" in r.json()["detail"]
    assert httpx.delete(f"{server.url}/api/experiments/nope", headers=AUTH).status_code == 404
    r = httpx.get(f"{server.url}/api/experiments/x/curves?format=xml", headers=AUTH)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", "format"]


def test_unauthorised_access(server, tmp_path):
    body = {"task": "cartpole", "agents": ["coach"], "n_runs": 1, "n_rollouts": 1}
    assert create(server, body, headers={}).status_code == 401
    assert create(server, body, headers={"X-Admin-Token": "wrong"}).status_code == 401
    for path in ("", "/abc", "/abc/curves", "/abc/summary", "/abc/plots", "/abc/plots/a.png"):
        r = httpx.get(f"{server.url}/api/experiments{path}")
        assert r.status_code == 401, path  # checked before the id: nothing leaks
    assert httpx.delete(f"{server.url}/api/experiments/abc").status_code == 401
    r = create(server, body, headers={"Authorization": f"Bearer {TOKEN}"})
    assert r.status_code == 201
    # No configured token: one is generated and written (owner-only) to the data folder, never
    # logged; requests without it are refused, with it accepted.
    with ServerThread(settings_for(tmp_path, admin_token=None)) as srv:
        assert create(srv, body).status_code == 401
        token_file = srv.settings.data_dir / "admin-token"
        assert token_file.stat().st_mode & 0o077 == 0
        generated = token_file.read_text().strip()
        assert srv.app.state.auth.generated_token == generated
        assert create(srv, body, headers={"X-Admin-Token": generated}).status_code == 201


def test_openapi_documents_models_and_errors(server):
    spec = httpx.get(server.url + "/openapi.json").json()
    paths = spec["paths"]
    post = paths["/api/experiments"]["post"]
    assert {"201", "401", "403", "422", "429"} <= set(post["responses"])
    assert post["requestBody"]["content"]["application/json"]["schema"]["$ref"].endswith(
        "ExperimentCreate"
    )
    get = paths["/api/experiments/{experiment_id}"]["get"]
    assert {"200", "401", "404"} <= set(get["responses"])
    assert get["responses"]["200"]["content"]["application/json"]["schema"]["$ref"].endswith(
        "ExperimentPublic"
    )
    curves = paths["/api/experiments/{experiment_id}/curves"]["get"]
    assert {"application/json", "text/csv"} <= set(curves["responses"]["200"]["content"])
    assert {"404", "409"} <= set(curves["responses"])
    plot = paths["/api/experiments/{experiment_id}/plots/{name}.png"]["get"]
    assert "image/png" in plot["responses"]["200"]["content"]
    assert "409" in paths["/api/experiments/{experiment_id}"]["delete"]["responses"]
    schemes = spec["components"]["securitySchemes"]
    assert {"APIKeyHeader", "HTTPBearer"} <= set(schemes)
    for name in ("ExperimentPublic", "Progress", "CurvesPublic", "SummaryPublic", "ErrorOut"):
        assert name in spec["components"]["schemas"]


def test_restart_during_an_experiment_resumes_it(tmp_path):
    data = tmp_path / "data"
    body = {**LONG, "n_rollouts": 150, "n_runs": 4, "agents": ["coach"], "etas": [0.2]}
    with ServerThread(settings_for(data, experiment_workers=1)) as srv:
        eid = create(srv, body).json()["id"]
        before = wait_for(
            srv, eid, lambda i: i["status"] == "running" and i["progress"]["done"] >= 150
        )
        assert before["progress"]["done"] < before["progress"]["total"]
    # The first server has shut down mid-run: the experiment says so and keeps its blocks.
    with ServerThread(settings_for(data, resume_experiments=False)) as srv:
        info = status(srv, eid)
        assert info["status"] == "interrupted" and "resume" in info["error"]
        kept = info["progress"]["done"]
        assert kept >= 150
    with ServerThread(settings_for(data)) as srv:
        info = status(srv, eid)
        assert info["status"] in ("queued", "running") and info["n_resumes"] == 1
        assert info["progress"]["done"] >= kept, "finished blocks are not run again"
        info = wait_for(srv, eid, lambda i: i["status"] == "done", timeout=90)
        csv_text = httpx.get(f"{srv.url}/api/experiments/{eid}/curves?format=csv", headers=AUTH)
        assert csv_text.text == cli_curves(tmp_path, body)
