"""The /api/experiments REST API over a real uvicorn server and a real SQLite file."""

from __future__ import annotations

import csv
import io
import time
from dataclasses import MISSING, fields
from pathlib import Path

import httpx
import pytest

from coachlab.cli import build_parser
from coachlab.cli import main as cli_main
from coachlab.server.runner import ServerThread
from coachlab.server.settings import Settings
from coachlab.teaching.experiments.blocks import total_rollouts
from coachlab.teaching.experiments.presets import PRESETS, resolve
from coachlab.teaching.experiments.spec import ExperimentSpec, Placement

TOKEN = "t0ken"
AUTH = {"X-Admin-Token": TOKEN}
#: Every option of the spec, under the one name the CLI and the REST API share.
TINY = {
    "task": "cartpole",
    "agents": ["coach", "pibb-cma", "sequential"],
    "eta": [0.0, 0.2],
    "runs": 4,
    "rollouts": 20,
    "block_runs": 2,
    "seed": 11,
    "sigma0": 25.0,
    "coach_episodes": 5,
    "advice_rollouts": 15,
    "epsilon0": 0.5,
    "epsilon_decay": 0.9,
    "delay": 3,
    "teacher": "rbf",
    "robust_sure": 3,
    "robust_chance_until": 5,
}
#: Long enough to still be running when cancelled or interrupted (cart-pole, 5000-step episodes).
LONG = {
    "task": "cartpole",
    "agents": ["pibb-cma"],
    "runs": 8,
    "rollouts": 3000,
    "block_runs": 1,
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


def cli_argv(body: dict) -> list[str]:
    """The ``coachlab experiment`` arguments of a REST body: each key is ``--key-with-dashes``
    (the task positional), lists comma-separated; nothing is renamed."""
    args = ["experiment"]
    for key, value in body.items():
        text = ",".join(str(v) for v in value) if isinstance(value, list) else str(value)
        args += [text] if key == "task" else ["--" + key.replace("_", "-"), text]
    return args


def cli_curves(tmp_path: Path, body: dict) -> bytes:
    out = tmp_path / "cli"
    assert cli_main([*cli_argv(body), "--jobs", "1", "--no-progress", "--out", str(out)]) == 0
    return (out / "curves.csv").read_bytes()


def test_tiny_experiment_progress_and_curves_identical_to_the_cli(server, tmp_path):
    r = create(server, TINY)
    assert r.status_code == 201, r.text
    created = r.json()
    assert created["status"] in ("queued", "running")
    # coach and sequential at 2 etas, pibb-cma once: 5 x 4 runs x 20 rollouts
    assert created["progress"]["total"] == 400
    seen = []
    info = wait_for(
        server, created["id"], lambda i: seen.append(i["progress"]) or i["status"] == "done"
    )
    assert info["progress"] == {
        "done": 400,
        "total": 400,
        "fraction": 1.0,
        "elapsed_s": None,
        "eta_s": 0.0,
    }
    assert all(a["done"] <= b["done"] for a, b in zip(seen, seen[1:], strict=False))
    assert info["error"] is None and info["wall_time_s"] > 0
    base = f"{server.url}/api/experiments/{created['id']}"

    csv_bytes = httpx.get(base + "/curves?format=csv", headers=AUTH).content
    assert csv_bytes == cli_curves(tmp_path, TINY), "API curves differ from the CLI's curves.csv"
    csv_text = csv_bytes.decode()

    as_json = httpx.get(base + "/curves", headers=AUTH).json()
    rows = list(csv.reader(io.StringIO(csv_text)))
    assert as_json["columns"] == rows[0]
    assert len(as_json["rows"]) == len(rows) - 1 == 480  # PS agents are repeated at each eta
    for (agent, eta, run, i, cost, policy, n_fb), row in zip(
        as_json["rows"], rows[1:], strict=True
    ):
        formatted = [agent, f"{eta:g}", str(run), str(i), f"{cost:.6g}"]
        formatted += ["" if policy is None else f"{policy:.6g}", str(n_fb)]
        assert formatted == row

    summary = httpx.get(base + "/summary", headers=AUTH).json()
    assert summary["spec"] == TINY  # every field given, under the names the CLI took too
    assert set(summary["results"]) == {"0", "0.2"}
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


def test_a_preset_with_overrides_gives_the_clis_bytes(server, tmp_path):
    body = {"preset": "fig12", "runs": 2, "rollouts": 6, "block_runs": 1, "seed": 2}
    r = create(server, body)
    assert r.status_code == 201, r.text
    spec = r.json()["spec"]
    # fig12's own fields (typed here from the paper's Fig. 12 set-up), the body's on top
    assert spec["task"] == "arm" and spec["advice_rollouts"] == 5 and spec["coach_episodes"] == 5
    assert spec["runs"] == 2 and spec["rollouts"] == 6 and spec["epsilon0"] == 0.6
    wait_for(server, r.json()["id"], lambda i: i["status"] == "done")
    api_csv = httpx.get(
        f"{server.url}/api/experiments/{r.json()['id']}/curves?format=csv", headers=AUTH
    )
    assert api_csv.content == cli_curves(tmp_path, body)


def test_cli_flags_and_rest_body_are_generated_from_the_spec(server):
    schema = httpx.get(server.url + "/openapi.json").json()["components"]["schemas"]
    body = schema["ExperimentCreate"]["properties"]
    assert "required" not in schema["ExperimentCreate"]  # every field has a default (or a preset)
    parser = build_parser()._subparsers._group_actions[0].choices["experiment"]  # noqa: SLF001
    actions = {a.dest: a for a in parser._actions}  # noqa: SLF001
    spec_fields = [*fields(ExperimentSpec), *fields(Placement)]
    names = {f.name for f in spec_fields}
    assert set(body) == names | {"preset"}
    # --task-option only folds options into the task name (gym:ID?k=v), which REST takes whole.
    cli_only = {"preset", "help", "out", "jobs", "no_progress", "task_option"}
    assert set(actions) == names | cli_only
    for f in spec_fields:
        action, prop = actions[f.name], body[f.name]
        if f.default is MISSING:  # the task: positional, or from a preset
            assert action.option_strings == [] and action.default is None
            assert prop.get("default") is None  # FastAPI leaves a null default out
            continue
        assert action.option_strings == ["--" + f.name.replace("_", "-")]
        assert action.default == f.default, f.name
        default = list(f.default) if isinstance(f.default, tuple) else f.default
        assert prop.get("default") == default, f.name
        assert (
            f.metadata["option"].help in action.help
            and prop["description"] == action.help.split(" (default")[0]
        )
    # The numbers, typed by hand: the CLI's 50 runs x 500 rollouts are the REST defaults.
    assert body["runs"]["default"] == actions["runs"].default == 50
    assert body["rollouts"]["default"] == actions["rollouts"].default == 500
    assert body["eta"]["items"] == {"type": "number", "minimum": 0, "maximum": 1}


def test_the_default_cap_admits_the_cli_defaults_and_every_preset():
    cap = Settings.model_fields["max_experiment_rollouts"].default
    assert total_rollouts(ExperimentSpec(task="cartpole")) <= cap
    for name in PRESETS:
        assert total_rollouts(resolve(name, {})) <= cap, name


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
    eid2 = create(server, {**TINY, "rollouts": 5, "agents": ["coach"]}).json()["id"]
    assert wait_for(server, eid2, lambda i: i["status"] != "running")["status"] in (
        "done",
        "queued",
    )


def test_bad_input_and_unknown_ids(server):
    r = create(server, {"task": "nope", "agents": ["coach"], "eta": [2]})
    assert r.status_code == 422
    locs = [e["loc"] for e in r.json()["detail"]]
    assert ["body", "eta", 0] in locs
    # Task names are open (plugins, gym:ENV_ID): checked by the registry, which names them.
    r = create(server, {"task": "nope", "agents": ["coach"]})
    assert r.status_code == 422 and "nope" in r.text
    r = create(server, {"task": "cartpole", "agents": []})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "agents"]
    r = create(server, {"task": "cartpole", "agents": ["coach"], "runs": 0})
    assert r.json()["detail"][0]["loc"] == ["body", "runs"]
    r = create(server, {"agents": ["coach"]})
    assert r.status_code == 422 and "give a task" in r.json()["detail"][0]["msg"]
    r = create(server, {"task": "cartpole", "preset": "fig5"})
    assert r.status_code == 422 and "not both" in r.json()["detail"][0]["msg"]
    r = create(server, {"task": "cartpole", "address": "auto"})
    assert r.status_code == 422 and "executor ray" in r.json()["detail"][0]["msg"]
    r = create(server, {"task": "cartpole", "agents": ["coach"], "bogus": 1})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "bogus"]
    r = create(server, {"task": "cartpole", "agents": ["coach", "pibb"], "rollouts": 1000})
    assert r.status_code == 422  # 2 agents x 50 runs (the default) x 1000 rollouts
    err = r.json()["detail"][0]
    assert err["loc"] == ["body", "rollouts"] and "cap of 50000 rollouts" in err["msg"]
    assert "100000" in err["msg"]
    for path in ("", "/curves", "/curves?format=csv", "/summary", "/plots", "/plots/x.png"):
        r = httpx.get(f"{server.url}/api/experiments/doesnotexist{path}", headers=AUTH)
        assert r.status_code == 404, path
        assert "doesnotexist" in r.json()["detail"]
    assert httpx.delete(f"{server.url}/api/experiments/nope", headers=AUTH).status_code == 404
    r = httpx.get(f"{server.url}/api/experiments/x/curves?format=xml", headers=AUTH)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", "format"]


def test_unauthorised_access(server, tmp_path):
    body = {"task": "cartpole", "agents": ["coach"], "runs": 1, "rollouts": 1}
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
    # eta 0: COACH learns to balance, so its episodes grow long and the run lasts some seconds
    # (at eta 0.2 the rebuilt teacher's COACH barely learns: short episodes, and the whole run
    # could end before the server is shut down).
    body = {**LONG, "rollouts": 300, "runs": 4, "agents": ["coach"], "eta": [0.0]}
    with ServerThread(settings_for(data, experiment_workers=1)) as srv:
        eid = create(srv, body).json()["id"]
        before = wait_for(
            srv, eid, lambda i: i["status"] == "running" and i["progress"]["done"] >= 300
        )
        assert before["progress"]["done"] < before["progress"]["total"]
    # The first server has shut down mid-run: the experiment says so and keeps its blocks.
    with ServerThread(settings_for(data, resume_experiments=False)) as srv:
        info = status(srv, eid)
        assert info["status"] == "interrupted" and "resume" in info["error"]
        kept = info["progress"]["done"]
        assert kept >= 300
    with ServerThread(settings_for(data)) as srv:
        info = status(srv, eid)
        assert info["status"] in ("queued", "running") and info["n_resumes"] == 1
        assert info["progress"]["done"] >= kept, "finished blocks are not run again"
        info = wait_for(srv, eid, lambda i: i["status"] == "done", timeout=90)
        csv_bytes = httpx.get(f"{srv.url}/api/experiments/{eid}/curves?format=csv", headers=AUTH)
        assert csv_bytes.content == cli_curves(tmp_path, body)
