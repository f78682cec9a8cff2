"""coachlab.client against a real server: experiments end to end, errors as ApiError."""

from __future__ import annotations

import json

import httpx
import pytest

from coachlab.client import ApiError, CoachlabClient, CurvesTable, split_url
from coachlab.server.runner import ServerThread
from coachlab.server.settings import Settings


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    settings = Settings(
        port=0, data_dir=tmp_path_factory.mktemp("data"), viser=False, admin_token="abc"
    )
    srv = ServerThread(settings).start()
    yield srv
    srv.stop()


def test_experiment_round_trip(server):
    seen = []
    with CoachlabClient(server.url, token="abc") as api:
        exp = api.create_experiment(
            "cartpole", ["coach", "teacher"], eta=[0.2], runs=2, rollouts=10, seed=4
        )
        assert exp.is_active and exp.progress.total == 20
        done = api.wait(exp.id, timeout=60, poll_s=0.1, on_progress=seen.append)
        assert done.status == "done" and not done.is_active and seen
        assert done.progress.fraction == 1.0 and done.plots
        table = api.curves(exp.id)
        assert isinstance(table, CurvesTable) and len(table.rows) == 20
        costs = table.costs("coach", 0.2)
        assert len(costs) == 2 and len(costs[0]) == 10
        csv_text = api.curves_csv(exp.id)
        assert csv_text.splitlines()[0] == ",".join(table.columns)
        assert len(csv_text.splitlines()) == 21
        summary = api.summary(exp.id)
        assert summary["teacher_cost"] is not None and "0.2" in summary["results"]
        assert api.plot(exp.id, done.plots[0]).startswith(b"\x89PNG")
        assert set(api.plots(exp.id)) == set(done.plots)
        assert exp.id in [e.id for e in api.experiments()]
        with pytest.raises(ApiError) as info:
            api.cancel(exp.id)
        assert info.value.status == 409


def test_errors_are_api_errors(server):
    with CoachlabClient(server.url, token="abc") as api:
        with pytest.raises(ApiError) as info:
            api.create_experiment("cartpole", ["coach"], runs=0)
        assert info.value.status == 422 and "runs" in str(info.value)
        with pytest.raises(ApiError) as info:
            api.experiment("nope")
        assert info.value.status == 404
    with CoachlabClient(server.url) as anonymous:
        with pytest.raises(ApiError) as info:
            anonymous.experiments()
        assert info.value.status == 401


def test_split_url():
    assert split_url("ws://h:1", "s") == ("http://h:1", "ws://h:1/ws/teach/s")
    assert split_url("https://h/x", "s") == ("https://h", "wss://h/ws/teach/s")
    with pytest.raises(ValueError):
        split_url("ftp://h", "s")


def test_create_experiment_sends_only_what_is_given():
    sent = []

    def handler(request: httpx.Request) -> httpx.Response:
        sent.append(json.loads(request.content))
        return httpx.Response(422, json={"detail": "captured"})

    with CoachlabClient("http://test", transport=httpx.MockTransport(handler)) as api:
        for call in (
            lambda: api.create_experiment(preset="fig12", runs=3),
            lambda: api.create_experiment("cartpole", ("coach",), eta=(0, 0.2), rollouts=7),
        ):
            with pytest.raises(ApiError):
                call()
    # The server's defaults (the CLI's) apply to everything not sent; tuples go as arrays.
    assert sent == [
        {"preset": "fig12", "runs": 3},
        {"task": "cartpole", "agents": ["coach"], "eta": [0, 0.2], "rollouts": 7},
    ]
