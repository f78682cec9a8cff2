"""``gym:ENV_ID`` tasks live over a real uvicorn server and websocket, in the REST experiments API
and the CLI, and their errors (422 over HTTP, a usage error on the CLI)."""

from __future__ import annotations

import base64
import io
import json
import time
from typing import Any

import gymnasium
import httpx
import numpy as np
import pytest
from gymnasium import spaces
from PIL import Image
from sqlalchemy import select
from sqlalchemy.orm import Session
from websockets.sync.client import connect

from coachlab.cli import main as cli_main
from coachlab.server.protocol import FrameMsg, HelloMsg, StateMsg, server_adapter
from coachlab.server.runner import ServerThread
from coachlab.server.settings import Settings
from coachlab.storage.db import open_engine
from coachlab.storage.models import EpisodeRow, FeedbackEventRow
from coachlab.storage.studies import TeachingDef

TOKEN = "t0ken"
AUTH = {"X-Admin-Token": TOKEN}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    settings = Settings(
        port=0,
        data_dir=tmp_path_factory.mktemp("data"),
        viser=False,
        admin_token=TOKEN,
        experiment_workers=1,
        max_concurrent_experiments=1,
    )
    srv = ServerThread(settings).start()
    yield srv
    srv.stop()


def recv_until(ws, kind: str, timeout: float = 10.0, pred=lambda m: True, seen=None) -> dict:
    """The next message of type ``kind`` satisfying ``pred``; ``seen`` collects all received."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = json.loads(ws.recv(timeout=deadline - time.monotonic()))
        server_adapter.validate_python(msg)
        if seen is not None:
            seen.append(msg)
        if msg["type"] == kind and pred(msg):
            return msg
    raise AssertionError(f"no {kind} within {timeout} s")


def create(server, **body) -> httpx.Response:
    return httpx.post(server.url + "/api/sessions", json=body, timeout=30)


def decode(image: str) -> Image.Image:
    assert image.startswith("data:image/jpeg;base64,")
    return Image.open(io.BytesIO(base64.b64decode(image.split(",", 1)[1])))


def logged(server, sid: str) -> tuple[list[EpisodeRow], list[FeedbackEventRow]]:
    engine = open_engine(server.settings.resolved_database_url())
    try:
        deadline = time.monotonic() + 10
        while True:
            with Session(engine) as db:
                eps = list(db.scalars(select(EpisodeRow).where(EpisodeRow.session_id == sid)))
                keys = list(
                    db.scalars(select(FeedbackEventRow).where(FeedbackEventRow.session_id == sid))
                )
            if (eps and keys) or time.monotonic() > deadline:
                return eps, keys
            time.sleep(0.1)
    finally:
        engine.dispose()


def test_pendulum_live_session_states_frames_keys_and_logged_episodes(server):
    r = create(server, task="gym:Pendulum-v1", seed=3, max_steps=40)
    assert r.status_code == 201, r.text
    sid = r.json()["session_id"]
    with connect(f"{server.ws_url}/ws/teach/{sid}") as ws:
        hello = HelloMsg.model_validate(json.loads(ws.recv(timeout=10)))
        assert hello.task == "gym:Pendulum-v1" and hello.frames and hello.bodies == []
        assert hello.view_path is None  # no 3-D scene: no viser view for this task
        assert [k.key for k in hello.keymap] == ["ArrowLeft", "ArrowRight"]
        assert hello.action_low == [-2.0] and hello.action_high == [2.0]
        # A connecting viewer gets the picture at once (sent before the coalesced state).
        picture = FrameMsg.model_validate(json.loads(ws.recv(timeout=10)))
        first = StateMsg.model_validate(recv_until(ws, "state"))
        assert len(first.state) == 5  # pool, slot, cos theta, sin theta, theta_dot
        np.testing.assert_allclose(first.state[2] ** 2 + first.state[3] ** 2, 1.0, rtol=1e-5)
        image = decode(picture.image)
        assert image.format == "JPEG" and max(image.size) <= 320
        ws.send(json.dumps({"type": "key", "key": "ArrowRight", "action": "down"}))
        ack = recv_until(ws, "feedback_ack")
        assert ack["applied"] and ack["h"] == [1.0]
        ws.send(json.dumps({"type": "key", "key": "ArrowRight", "action": "up"}))
        states: list[dict] = []
        end = recv_until(ws, "episode_end", seen=states)
        assert end["steps"] == 40 and end["reason"] == "max_steps"
        assert end["cost"] > 0  # Pendulum-v1 rewards are <= 0, so costs are >= 0
        n_frames = sum(m["type"] == "frame" for m in states)
        n_states = sum(m["type"] == "state" for m in states)
        # Pictures stream during the episode, at most FRAME_HZ = 15 a second vs. 30 states.
        assert 0 < n_frames < n_states, (n_frames, n_states)
    eps, keys = logged(server, sid)
    assert [e.i_episode for e in eps][:1] == [0]
    assert eps[0].n_steps == 40 and eps[0].cost == pytest.approx(end["cost"])
    assert any(k.key == "ArrowRight" and k.is_applied for k in keys)


def test_mountain_car_teleop_drives_the_car(server):
    r = create(server, task="gym:MountainCarContinuous-v0", seed=4, mode="teleop", max_steps=60)
    assert r.status_code == 201, r.text
    sid = r.json()["session_id"]
    with connect(f"{server.ws_url}/ws/teach/{sid}") as ws:
        hello = json.loads(ws.recv(timeout=10))
        assert hello["frames"] and hello["action_high"] == [1.0]
        start = recv_until(ws, "state")
        ws.send(json.dumps({"type": "key", "key": "ArrowRight", "action": "down"}))
        recv_until(ws, "feedback_ack")
        pushed = recv_until(ws, "state", pred=lambda m: m["action"] == [1.0])
        later = recv_until(ws, "state", pred=lambda m: m["step"] >= pushed["step"] + 10)
        # Full throttle right for 10+ steps: the velocity (obs1) grows (+0.0015 * 1 per step
        # minus 0.0025 cos(3 x) gravity, positive near the valley floor at x ~ -0.5).
        assert later["state"][3] > start["state"][3]
        recv_until(ws, "episode_end")
    eps, keys = logged(server, sid)
    assert eps and eps[0].mode == "teleop" and eps[0].n_steps == 60
    assert keys


class _Unbounded(gymnasium.Env[Any, Any]):
    observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float64)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float64)

    def reset(self, *, seed: int | None = None, options: Any = None) -> Any:
        super().reset(seed=seed)
        return np.zeros(2), {}

    def step(self, action: Any) -> Any:
        return np.zeros(2), 0.0, False, False, {}


@pytest.mark.parametrize(
    ("task", "needed"),
    [
        ("gym:NoSuchEnv-v0", "unknown Gymnasium env id"),
        ("gym:CartPole-v1", "action space must be"),
        ("gym:coachlab_ws_test/Unbounded-v0", "feature_low and feature_high"),
        ("nosuchtask", "gym:ENV_ID"),
    ],
)
def test_bad_tasks_are_422_naming_what_is_needed(server, task, needed):
    if "coachlab_ws_test/Unbounded-v0" not in gymnasium.registry:
        gymnasium.register("coachlab_ws_test/Unbounded-v0", entry_point=_Unbounded)
    r = create(server, task=task)
    assert r.status_code == 422 and needed in r.text, r.text
    r = httpx.post(
        server.url + "/api/experiments",
        json={"task": task, "agents": ["pibb-cma"], "n_runs": 1, "n_rollouts": 2},
        headers=AUTH,
    )
    assert r.status_code == 422 and needed in r.text, r.text
    assert httpx.get(server.url + "/api/health").status_code == 200  # the server lives on


def test_rest_experiment_and_cli_run_a_gym_task(server, tmp_path, capsys):
    body = {
        "task": "gym:Pendulum-v1?max_steps=20",
        "agents": ["pibb-cma"],
        "n_runs": 2,
        "n_rollouts": 3,
        "runs_per_block": 1,
        "seed": 2,
    }
    r = httpx.post(server.url + "/api/experiments", json=body, headers=AUTH, timeout=30)
    assert r.status_code == 201, r.text
    eid = r.json()["id"]
    deadline = time.monotonic() + 120
    info = {}
    while time.monotonic() < deadline:
        info = httpx.get(f"{server.url}/api/experiments/{eid}", headers=AUTH).json()
        if info["status"] in ("done", "failed", "error"):
            break
        time.sleep(0.2)
    assert info["status"] == "done", info
    api_csv = httpx.get(f"{server.url}/api/experiments/{eid}/curves?format=csv", headers=AUTH)
    out = tmp_path / "cli"
    args = ["experiment", "gym:Pendulum-v1", "--task-option", "max_steps=20", "--agents",
            "pibb-cma", "--runs", "2", "--rollouts", "3", "--block-runs", "1", "--seed", "2",
            "--jobs", "1", "--no-progress", "--out", str(out)]  # fmt: skip
    assert cli_main(args) == 0
    assert (out / "curves.csv").read_text() == api_csv.text  # same spec, same bits
    assert cli_main(["experiment", "gym:CartPole-v1", "--no-progress", "--out", str(out)]) == 2
    assert "action space must be" in capsys.readouterr().err
    assert cli_main(["experiment", "gym:Pendulum-v1", "--agents", "coach", "--out", str(out)]) == 2
    assert "no simulated teacher" in capsys.readouterr().err


def test_study_files_take_gym_tasks():
    assert TeachingDef(task="gym:Pendulum-v1", episodes=2).task == "gym:Pendulum-v1"
    with pytest.raises(ValueError, match="action space must be"):
        TeachingDef(task="gym:CartPole-v1", episodes=2)
