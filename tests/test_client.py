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


class _ScriptedSocket:
    """A websocket stand-in: ``recv`` returns the scripted messages in order, then times out."""

    def __init__(self, messages):
        self.inbox = [json.dumps(m) for m in messages]
        self.sent = []

    def recv(self, timeout=None):
        if not self.inbox:
            raise TimeoutError
        return self.inbox.pop(0)

    def send(self, text):
        self.sent.append(json.loads(text))


class _OnePress:
    """A teacher that presses ArrowLeft at the first state it sees, and never again."""

    def __init__(self):
        self.pressed = False

    def on_state(self, msg, now):
        from coachlab.teaching.live_teacher import KeyPress

        if self.pressed:
            return []
        self.pressed = True
        frame = int(msg["frame_id"])
        return [KeyPress(now, "ArrowLeft", "down", frame, (1.0,)),
                KeyPress(now + 0.04, "ArrowLeft", "up", frame, (1.0,))]  # fmt: skip


def test_teacher_counts_the_ack_of_a_press_sent_just_before_the_last_episode_ended():
    from coachlab.client import TeacherReport, _loop

    state = {"type": "state", "frame_id": 1, "episode": 0, "step": 1}
    end = {"type": "episode_end", "episode": 0, "cost": -1.0}
    ack = {"type": "feedback_ack", "action": "down", "applied": True, "seq": 1}
    # The press goes out, the episode (the last one asked for) ends, then its ack arrives.
    ws = _ScriptedSocket([state, end, ack, {"type": "state", "frame_id": 2}])
    report = TeacherReport("s")
    _loop(ws, _OnePress(), report, 1, None, None)
    assert report.reason == "episodes" and report.n_presses == 1 and report.n_applied == 1
    # Down, then the key-up of the still-held key at the end (a person lifting the finger).
    assert [(m["action"], m["frame_id"]) for m in ws.sent] == [("down", 1), ("up", 1)]
    # No ack ever comes: the teacher stops waiting (here at once, the socket times out).
    ws = _ScriptedSocket([state, end])
    report = TeacherReport("s")
    _loop(ws, _OnePress(), report, 1, None, None)
    assert report.n_presses == 1 and report.n_applied == 0
