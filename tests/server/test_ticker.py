"""The realtime loop's mechanics: one ticker for every session, phases, the state message."""

from __future__ import annotations

import asyncio
import json

import numpy as np

from coachlab.server.manager import N_SLOTS, Connection, LiveSession, Ticker
from coachlab.teaching.session import SessionConfig


def _live(seed: int = 1) -> LiveSession:
    return LiveSession(
        f"{seed:032d}",
        SessionConfig(task="cartpole", seed=seed),
        recorder=None,
        view=None,
        pause_when_disconnected=False,
    )


def test_sessions_are_spread_over_the_phases_of_the_period():
    async def run() -> list[int]:
        ticker = Ticker(0.02)
        for i in range(2 * N_SLOTS + 3):
            _live(i).start(ticker)
        sizes = [len(slot) for slot in ticker.slots]
        await ticker.stop()
        return sizes

    # 23 sessions over 10 phases: each new one joins the emptiest, so 3 phases hold 3, 7 hold 2.
    assert sorted(run_loop(run()), reverse=True) == [3, 3, 3] + [2] * 7


def test_one_ticker_steps_every_running_session_and_a_failing_one_is_paused_alone():
    async def run() -> tuple[list[int], list[bool], list[int]]:
        ticker = Ticker(0.02)
        sessions = [_live(i) for i in range(4)]
        for live in sessions:
            live.start(ticker)

        def broken(event: object) -> list[object]:
            raise RuntimeError("a bug in one session")

        sessions[1].session.handle = broken  # type: ignore[method-assign]
        sessions[2].session.is_paused = True  # paused: not stepped
        while sessions[0].session.frame_id < 25:
            await asyncio.sleep(0.01)
        steps = [live.session.frame_id for live in sessions]
        await ticker.stop()
        return steps, [live.session.is_paused for live in sessions], [s.n_ticks for s in sessions]

    steps, paused, n_ticks = run_loop(run())
    assert steps[2] == 0 and steps[1] == 0  # paused, and broken (then paused by the ticker)
    assert paused == [False, True, True, False]
    assert n_ticks[1] == 1 and n_ticks[2] == 0
    # Sessions 0 and 3 share the ticker's periods: they are at most a period apart.
    assert abs(steps[0] - steps[3]) <= 1 and steps[3] >= 24


def test_a_paused_ticker_waits_and_a_resumed_session_wakes_it():
    async def run() -> tuple[int, int]:
        ticker = Ticker(0.02)
        live = _live()
        live.session.is_paused = True
        live.start(ticker)
        await asyncio.sleep(0.1)
        idle_ticks = live.n_ticks
        live.session.is_paused = False
        live._update_running()
        while live.n_ticks < 3:
            await asyncio.sleep(0.01)
        await ticker.stop()
        return idle_ticks, live.n_ticks

    idle_ticks, n_ticks = run_loop(run())
    assert idle_ticks == 0 and n_ticks >= 3


def test_the_state_message_has_every_field_rounded_to_six_decimals():
    async def run() -> tuple[dict, LiveSession]:
        live = _live(7)
        conn = Connection(ws=None)  # type: ignore[arg-type]
        live.connections.add(conn)
        ticker = Ticker(0.02)
        live.start(ticker)
        while live.session.frame_id < 5:
            await asyncio.sleep(0.01)
        await ticker.stop()
        assert conn.latest is not None
        return json.loads(conn.latest), live

    msg, live = run_loop(run())
    frame = live.session.frame()
    # Expected by hand: what json.dumps gave before, round(v, 6) per value.
    state = live.session.state
    # The ticker may step once more between the poll that saw frame 5 and its stop (a loaded
    # machine): the message is the session's last frame either way.
    assert msg["type"] == "state" and msg["frame_id"] == frame.frame_id >= 5
    assert msg["state"] == [round(float(v), 6) for v in state]
    x, theta = float(state[0]), float(state[2])
    pole = msg["poses"]["/pole"]
    # Cart-pole scene: the pole's centre is half a pole length (0.5 m) from the pivot along
    # the pole, the pivot 0.1 m above the cart's centre; its rotation is theta about +y.
    assert np.allclose(pole["position"][0], x + 0.5 * np.sin(theta), atol=1e-6)
    assert np.allclose(pole["wxyz"], [np.cos(theta / 2), 0.0, np.sin(theta / 2), 0.0], atol=1e-6)
    assert msg["poses"]["/cart"]["position"][0] == round(x, 6)
    for name in ("action", "h"):
        assert len(msg[name]) == 1
    assert msg["cost_so_far"] == round(frame.cost_so_far, 6)
    assert (msg["held"], msg["mode"], msg["paused"], msg["finished"]) == ([], "teach", False, False)
    assert set(msg) == {
        "type", "frame_id", "episode", "step", "state", "poses", "action", "h", "cost_so_far",
        "held", "mode", "phase", "paused", "finished", "speed", "selection", "n_corrections",
    }  # fmt: skip


def run_loop(coro):  # type: ignore[no-untyped-def]
    """Run ``coro`` on a fresh event loop (the server's loop type is not needed here)."""
    return asyncio.run(coro)
