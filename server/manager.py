"""The realtime loop: live sessions, ticked together by one :class:`Ticker`, and their viewers.

A :class:`LiveSession` wraps one sans-I/O :class:`~coachlab.teaching.session.TeachingSession`.
One asyncio task per period (a :class:`Ticker`; every task of this repository has dt = 0.02 s)
ticks all the sessions against absolute deadlines (``next += dt``; never ``sleep(dt)``), so
sleep overshoot does not accumulate as drift; after a long stall (more than ``MAX_LAG``) it
re-anchors instead of bursting to catch up. The sessions are spread over :data:`N_SLOTS` phases
of the period, each phase ticking its sessions back to back (first every session's step, then
their states are encoded and handed to the connections), so a session's tick waits behind at
most its phase's others and the sends are spread evenly over the period. (A task per session,
measured with 50 sessions: 2,500 timer wake-ups a second, each a task switch, and ticks that
queued behind other sessions' sends; bench/live.py.) Key and control frames are turned into
events as they arrive and handled at once (the correction acts in the next tick). Effects go
to the log (a background writer: nothing here waits on the disk), to the 3-D view (a state hand-
over) and to the connections: reliable messages (acks, episode ends, errors) through a bounded
outbox, states through a one-slot mailbox that a slow client simply overwrites.

Garbage collection: a full (generation 2) collection walks every tracked object, and the
libraries a server imports (FastAPI, pydantic, SQLAlchemy, numpy, uvicorn) leave ~100k of them:
measured 30-110 ms per full collection, a stall of every session's tick. The manager therefore
moves everything alive at start-up, and each new session's long-lived objects, into the
permanent generation (:func:`gc.freeze`), so the collector only ever walks what ticks allocate.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import json
import logging
import secrets
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import msgspec
import numpy as np
from fastapi import WebSocket

from coachlab.server.protocol import (
    BodyInfo,
    EpisodeEndMsg,
    ErrorMsg,
    FeedbackAckMsg,
    HelloMsg,
    KeyBindingInfo,
    StoredMsg,
)
from coachlab.server.settings import Settings
from coachlab.server.view import ViewHub
from coachlab.sims.base import Scene
from coachlab.storage.recorder import LoggedSession, SessionRecorder
from coachlab.storage.writer import BatchWriter
from coachlab.teaching.events import (
    Control,
    ControlLogged,
    Effect,
    EpisodeEnded,
    ErrorRaised,
    Event,
    FeedbackLogged,
    Frame,
    KeyDown,
    PublishState,
    SessionFinished,
    StepSampled,
    Tick,
)
from coachlab.teaching.session import SessionConfig, TeachingSession, rebuild

log = logging.getLogger(__name__)

#: Re-anchor the tick schedule after falling this far behind [s] (e.g. the process was stopped).
MAX_LAG = 0.25
#: Most rendered frames a second a session streams to its page (tasks without a 3-D scene that
#: render themselves, e.g. gym: tasks); fewer if its ticks are slower [Hz].
FRAME_HZ = 15.0
#: Rendering runs on the event loop, so after a frame that took d seconds the next waits at
#: least FRAME_LOAD * d: rendering takes at most 1 / FRAME_LOAD of the loop's time (but a
#: picture comes at least every FRAME_GAP_MAX seconds; the first render, which loads the
#: renderer, is slow) [-].
FRAME_LOAD = 5.0
#: Longest wait between two pictures [s].
FRAME_GAP_MAX = 1.0
#: Reliable messages a connection may have unsent before it is closed as not reading.
MAX_OUTBOX = 1000
#: Seconds a refused client is told to wait (``Retry-After``): sessions end in minutes.
CAPACITY_RETRY_AFTER = 60
#: Phases of the tick period the sessions are spread over (a new session joins the emptiest);
#: 10 phases 2 ms apart: with 50 sessions a tick waits behind at most 4 others' steps.
N_SLOTS = 10
#: Decimals the state message keeps (micrometres, microradians: far below what a page shows).
STATE_DECIMALS = 6

_TICK = Tick()
_SCALE = 10.0**STATE_DECIMALS
_json = msgspec.json.Encoder()  # the state message's encoder: ~5x json.dumps on these dicts


class CapacityError(RuntimeError):
    """The server runs as many live sessions as it can hold at 50 Hz.

    Attributes:
        retry_after: Seconds to wait before trying again.
    """

    def __init__(self, message: str, *, retry_after: int) -> None:
        super().__init__(message)
        self.retry_after = retry_after


@dataclass(eq=False)
class Connection:
    """One websocket viewer of a session.

    Attributes:
        ws: The socket.
        latest: The newest state frame not yet sent (coalesced: later frames overwrite it).
        latest_frame: The newest rendered ``frame`` message not yet sent (coalesced too).
        outbox: Reliable messages not yet sent.
        wake: Set when there is something to send.
    """

    ws: WebSocket
    latest: str | None = None
    latest_frame: str | None = None
    outbox: deque[str] = field(default_factory=deque)
    wake: asyncio.Event = field(default_factory=asyncio.Event)
    is_closed: bool = False
    n_sent_states: int = 0
    n_coalesced: int = 0

    def send_reliable(self, text: str) -> None:
        """Queue a message that must arrive (never dropped; too many unsent closes the socket)."""
        self.outbox.append(text)
        self.wake.set()

    def send_state(self, text: str) -> None:
        """Offer the newest state (replacing an unsent older one)."""
        if self.latest is not None:
            self.n_coalesced += 1
        self.latest = text
        self.wake.set()

    def send_frame(self, text: str) -> None:
        """Offer the newest rendered picture (replacing an unsent older one)."""
        self.latest_frame = text
        self.wake.set()


def _rounded(values: list[float]) -> list[float]:
    """``values`` rounded to :data:`STATE_DECIMALS` decimals, in one numpy call for them all.

    ``rint(x * 10^d) / 10^d`` is what ``np.round`` computes, without its per-call overhead: the
    nearest multiple of 1e-6, which the encoder prints in its shortest form. (A ``round`` per
    value cost twice as much.)
    """
    flat: list[float] = (np.rint(np.array(values) * _SCALE) / _SCALE).tolist()
    return flat


class Ticker:
    """One asyncio task that ticks every live session of one period (see the module docstring).

    Args:
        dt: The period [s] (the sessions' task's ``spec.dt``).
        n_slots: Phases of the period the sessions are spread over.
    """

    def __init__(self, dt: float, n_slots: int = N_SLOTS) -> None:
        self.dt = dt
        self.slots: list[list[LiveSession]] = [[] for _ in range(n_slots)]
        self._wake = asyncio.Event()
        self._task: asyncio.Task[None] | None = None

    def add(self, live: LiveSession) -> None:
        """Tick ``live`` from now on, in the phase with the fewest sessions."""
        slot = min(self.slots, key=len)
        slot.append(live)
        if self._task is None:
            self._task = asyncio.get_running_loop().create_task(
                self._run(), name=f"ticker-{self.dt:g}"
            )
        self.wake()

    def remove(self, live: LiveSession) -> None:
        """Stop ticking ``live``."""
        for slot in self.slots:
            if live in slot:
                slot.remove(live)

    def wake(self) -> None:
        """A session may have started running: stop waiting for one."""
        self._wake.set()

    async def stop(self) -> None:
        """Cancel the task."""
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None

    async def _run(self) -> None:
        # Deadlines on perf_counter: uvloop's loop.time() is cached per iteration in whole ms.
        clock = time.perf_counter
        phase = self.dt / len(self.slots)
        base = clock()
        while True:
            if not any(live.is_running for slot in self.slots for live in slot):
                self._wake.clear()
                await self._wake.wait()
                base = clock()
            base += self.dt
            for i, slot in enumerate(self.slots):
                running = [live for live in slot if live.is_running]
                if not running:
                    continue
                deadline = base + i * phase
                delay = deadline - clock()
                if delay > 0:
                    await asyncio.sleep(delay)
                ticked = [(live, live.step(clock() - deadline)) for live in running]
                for live, effects in ticked:
                    if effects is not None:
                        live.after_step(effects)
            now = clock()
            if now - base > MAX_LAG:
                base = now


class LiveSession:
    """A teaching session being run live (see the module docstring).

    Attributes:
        id: Session id (32 hex digits, unguessable: the link is the access).
        session: The sans-I/O teaching session.
        connections: Its viewers.
        tick_lateness: Recent tick start times minus their deadlines [s].
        key_latency: Recent times from a correction's arrival to the tick that applied it [s].
    """

    def __init__(
        self,
        session_id: str,
        config: SessionConfig,
        *,
        recorder: SessionRecorder | None,
        view: ViewHub | None,
        pause_when_disconnected: bool,
        session: TeachingSession | None = None,
        stored_seq: int = 0,
    ) -> None:
        """Wrap a new session, or (``session`` given) one rebuilt from its log to resume it.

        ``stored_seq`` is the last input ``seq`` already in the log (a resumed session's).
        """
        self.id = session_id
        self.config = config
        is_resumed = session is not None
        self.session = session if session is not None else TeachingSession(config)
        self.recorder = recorder
        self.view = view
        self.has_view = False
        self.pause_when_disconnected = pause_when_disconnected
        self.connections: set[Connection] = set()
        # Control actions clients may not send (a study fixes speed, mode and episode count).
        self.locked_controls: frozenset[str] = frozenset()
        # Close after this long without a viewer [s] (None: the server's idle_timeout).
        self.idle_timeout: float | None = None
        # Called as observer(event, effects) after each handled event (a study's pacing/clock).
        self.observers: list[Callable[[Event, list[Effect]], None]] = []
        # A blinded study session: hello and state messages leave out the agent and its phase.
        self.is_blinded = False
        self.created_at = time.time()
        self.last_connected = time.monotonic()
        self.is_auto_paused = False
        self.tick_lateness: deque[float] = deque(maxlen=20_000)
        self.key_latency: deque[float] = deque(maxlen=5_000)
        self.n_ticks = 0
        self._awaiting: list[float] = []
        self._ticker: Ticker | None = None
        self._scene: Scene = self.session.task.scene()
        # Tasks without a 3-D scene that render themselves (gym: tasks) stream their frames.
        render = getattr(self.session.task, "render_frame", None)
        self._render: Callable[[Any], str | None] | None = (
            render
            if not self._scene.bodies and getattr(self.session.task, "can_render", False)
            else None
        )
        self._last_render = -float("inf")
        self._render_gap = 1.0 / FRAME_HZ
        self.n_feedback = 0
        # Logged inputs not yet confirmed on disk: (writer sequence number, input seq).
        self.unstored: deque[tuple[int, int]] = deque()
        self.stored_seq = stored_seq
        if recorder is not None:
            if is_resumed:
                recorder.resume()
            else:
                recorder.start(config, created_at=self.created_at)
        if pause_when_disconnected:
            self.handle(Control("pause", server_time=time.time(), source="server"))
            self.is_auto_paused = True
        self._update_running()

    # ------------------------------------------------------------------ lifecycle

    def start(self, ticker: Ticker) -> None:
        """Be ticked by ``ticker`` (the manager's for this task's period)."""
        self._ticker = ticker
        ticker.add(self)

    async def stop(self) -> None:
        """Stop ticking and close the viewers (the log is closed by the manager)."""
        if self._ticker is not None:
            self._ticker.remove(self)
            self._ticker = None
        for conn in list(self.connections):
            conn.is_closed = True
            conn.wake.set()

    @property
    def is_running(self) -> bool:
        """Whether the session's clock runs (not paused, not finished)."""
        return not (self.session.is_paused or self.session.is_finished)

    def step(self, late: float) -> list[Effect] | None:
        """One tick's session work, ``late`` seconds after its deadline; its effects.

        Only the session's step: the :class:`Ticker` steps every session of a phase before it
        carries out their effects (:meth:`after_step`), so no tick waits behind another
        session's encoding and sending. None when the tick failed (the session is paused).
        """
        self.tick_lateness.append(late)
        self.n_ticks += 1
        try:
            return self.session.handle(_TICK)
        except Exception:  # noqa: BLE001 - a bug in one session must not take the loop down
            self._tick_failed()
            return None

    def after_step(self, effects: list[Effect]) -> None:
        """Carry out a tick's effects (log, 3-D view, states to the connections)."""
        try:
            self._after(_TICK, effects, None)
        except Exception:  # noqa: BLE001 - as in step()
            self._tick_failed()

    def _tick_failed(self) -> None:
        log.exception("session %s: tick failed; pausing it", self.id)
        self.session.is_paused = True
        self._broadcast(ErrorMsg(code="internal", message="internal error; paused"))

    def _update_running(self) -> None:
        if self._ticker is not None and self.is_running:
            self._ticker.wake()

    # ------------------------------------------------------------------ events and effects

    def handle(self, event: Event, origin: Connection | None = None) -> None:
        """Feed an event to the session and carry out its effects."""
        self._after(event, self.session.handle(event), origin)

    def _after(self, event: Event, effects: list[Effect], origin: Connection | None) -> None:
        self._carry_out(effects, origin, event)
        for observer in self.observers:
            observer(event, effects)
        if not isinstance(event, Tick):
            self._update_running()

    def _carry_out(self, effects: list[Effect], origin: Connection | None, event: Event) -> None:
        for effect in effects:
            if self.recorder is not None and isinstance(
                effect,
                FeedbackLogged | ControlLogged | EpisodeEnded | StepSampled | SessionFinished,
            ):
                writer_seq = self.recorder.record(effect)
                if writer_seq is not None and isinstance(effect, FeedbackLogged | ControlLogged):
                    self.unstored.append((writer_seq, effect.seq))
            if isinstance(effect, PublishState):
                self._publish(effect.frame)
            elif isinstance(effect, FeedbackLogged):
                self.n_feedback += 1
                if effect.is_applied and effect.reason is None and isinstance(event, KeyDown):
                    self._awaiting.append(time.perf_counter())
                if origin is not None:
                    origin.send_reliable(
                        FeedbackAckMsg(
                            seq=effect.seq,
                            key=effect.key,
                            action=effect.kind,
                            frame_id=effect.frame_id,
                            seen_frame_id=effect.seen_frame_id,
                            h=list(effect.h),
                            applied=effect.is_applied,
                            # "ps_phase" would name the condition (Sequential and robust have it);
                            # the log keeps the true reason.
                            reason="inactive"
                            if self.is_blinded and effect.reason == "ps_phase"
                            else effect.reason,
                        ).model_dump_json()
                    )
            elif isinstance(effect, EpisodeEnded):
                self._broadcast(
                    EpisodeEndMsg(
                        episode=effect.i_episode,
                        cost=effect.cost,
                        steps=effect.n_steps,
                        reason=effect.reason,
                        mode=effect.mode,
                        phase="" if self.is_blinded else effect.phase,
                        n_feedback=effect.n_feedback,
                    )
                )
            elif isinstance(effect, ErrorRaised):
                msg = ErrorMsg(code=effect.code, message=effect.message)
                if origin is not None:
                    origin.send_reliable(msg.model_dump_json())

    def confirm_stored(self, writer: BatchWriter) -> None:
        """Tell the viewers which logged inputs are now on disk (a ``stored`` message).

        Called whenever the writer settles a batch. Inputs are settled in the order they were
        queued, so a cumulative ``seq`` (plus the rare refused ones) says it all.
        """
        settled = writer.stored_seq
        failed = []
        n_confirmed = 0
        while self.unstored and self.unstored[0][0] <= settled:
            writer_seq, input_seq = self.unstored.popleft()
            if not writer.is_stored(writer_seq):
                failed.append(input_seq)
            self.stored_seq = input_seq
            n_confirmed += 1
        if n_confirmed:
            self._broadcast(StoredMsg(seq=self.stored_seq, failed=failed))

    def _broadcast(self, msg: EpisodeEndMsg | ErrorMsg | StoredMsg) -> None:
        text = msg.model_dump_json()
        for conn in self.connections:
            conn.send_reliable(text)

    def _publish(self, frame: Frame) -> None:
        if frame.n_applied and self._awaiting:
            now = time.perf_counter()
            self.key_latency.extend(now - t for t in self._awaiting)
            self._awaiting.clear()
        if self.view is not None and self.has_view:
            self.view.push(self.id, self.session.state)
        if not self.connections:
            return
        text = self.state_json(frame)
        picture = self.frame_json(frame.frame_id, force=False)
        for conn in self.connections:
            conn.send_state(text)
            if picture is not None:
                conn.send_frame(picture)

    def _frame_image(self, force: bool) -> str | None:
        """A rendered frame (data URL) at most :data:`FRAME_HZ` times a second, or None.

        Slow renderers get fewer frames (see :data:`FRAME_LOAD`).
        """
        if self._render is None:
            return None
        now = time.monotonic()
        if not force and now - self._last_render < self._render_gap:
            return None
        self._last_render = now
        try:
            image = self._render(self.session.state)
        except Exception:  # noqa: BLE001 - a broken renderer must not stop the session
            log.exception("session %s: render failed; frames off", self.id)
            self._render = None
            return None
        took = time.monotonic() - now
        self._render_gap = min(FRAME_GAP_MAX, max(1.0 / FRAME_HZ, FRAME_LOAD * took))
        return image

    def frame_json(self, frame_id: int, *, force: bool) -> str | None:
        """A ``frame`` message (the rendered picture) when one is due (always if ``force``)."""
        image = self._frame_image(force)
        if image is None:
            return None
        return json.dumps({"type": "frame", "frame_id": frame_id, "image": image})

    def state_json(self, frame: Frame) -> str:
        """The ``state`` message of a frame (hot path: one rounding call, msgspec's encoder).

        Numbers are rounded to :data:`STATE_DECIMALS` decimals; the shape is checked by a test.
        """
        poses = self._scene.poses(self.session.state)
        n_state, n_action = len(frame.state), len(frame.action)
        flat = [*frame.state, *frame.action, *frame.h, frame.cost_so_far]
        for pos, q in poses.values():
            flat += pos.tolist()
            flat += q.tolist()
        values = _rounded(flat)
        i = 2 * n_action + n_state + 1
        pose_values: dict[str, dict[str, list[float]]] = {}
        for name, (pos, q) in poses.items():
            j = i + len(pos)
            pose_values[name] = {"position": values[i:j], "wxyz": values[j : j + len(q)]}
            i = j + len(q)
        msg = {
            "type": "state",
            "frame_id": frame.frame_id,
            "episode": frame.i_episode,
            "step": frame.step,
            "state": values[:n_state],
            "poses": pose_values,
            "action": values[n_state : n_state + n_action],
            "h": values[n_state + n_action : n_state + 2 * n_action],
            "cost_so_far": values[n_state + 2 * n_action],
            "held": frame.held,
            "mode": frame.mode,
            "phase": "" if self.is_blinded else frame.phase,
            "paused": frame.is_paused,
            "finished": frame.is_finished,
            "speed": frame.speed,
            "selection": frame.selection,
            "n_corrections": frame.n_corrections,
        }
        return _json.encode(msg).decode()

    def hello(self) -> HelloMsg:
        """The ``hello`` message for a (re)connecting viewer."""
        spec = self.session.task.spec
        scene = self._scene
        return HelloMsg(
            session_id=self.id,
            task=spec.name,
            agent="" if self.is_blinded else self.config.agent,
            mode=self.session.mode,
            dt=spec.dt,
            keymap=[KeyBindingInfo(key=b.key, label=b.label) for b in self.session.keymap.bindings],
            action_names=list(spec.action_names),
            action_low=list(spec.action_low),
            action_high=list(spec.action_high),
            bodies=[
                BodyInfo(name=b.name, shape=b.shape, size=list(b.size), color=list(b.color))
                for b in scene.bodies
            ],
            camera_position=list(scene.camera_position),
            camera_look_at=list(scene.camera_look_at),
            view_path=f"view/{self.id}/" if self.has_view else None,
            frames=self._render is not None,
            costs=list(self.session.costs),
            max_episodes=self.config.max_episodes,
            stored_seq=self.stored_seq,
        )

    # ------------------------------------------------------------------ viewers

    def attach(self, conn: Connection) -> None:
        """A viewer connected: greet it, show the current state, resume an auto-pause."""
        self.connections.add(conn)
        self.last_connected = time.monotonic()
        conn.send_reliable(self.hello().model_dump_json())
        frame = self.session.frame()
        conn.send_state(self.state_json(frame))
        picture = self.frame_json(frame.frame_id, force=True)
        if picture is not None:
            conn.send_frame(picture)
        if self.is_auto_paused:
            self.is_auto_paused = False
            self.handle(Control("resume", server_time=time.time(), source="server"))

    def detach(self, conn: Connection) -> None:
        """A viewer left: pause when nobody is watching (if configured)."""
        self.connections.discard(conn)
        conn.is_closed = True
        conn.wake.set()
        self.last_connected = time.monotonic()
        if not self.connections and self.pause_when_disconnected and not self.session.is_paused:
            self.handle(Control("pause", server_time=time.time(), source="server"))
            self.is_auto_paused = True


class SessionManager:
    """All live sessions of the process."""

    def __init__(self, settings: Settings, writer: BatchWriter | None, view: ViewHub | None):
        self.settings = settings
        self.writer = writer
        self.view = view
        self.sessions: dict[str, LiveSession] = {}
        self.tickers: dict[float, Ticker] = {}
        self._janitor: asyncio.Task[None] | None = None
        self._confirmer: asyncio.Task[None] | None = None
        self._resume_lock = asyncio.Lock()
        self._settled = asyncio.Event()

    def start(self) -> None:
        """Start the realtime side.

        Freezes the start-up heap out of the collector's way and starts the idle-session janitor
        and the task that tells clients when their input is stored.
        """
        gc.collect()
        gc.freeze()
        loop = asyncio.get_running_loop()
        self._janitor = loop.create_task(self._sweep(), name="janitor")
        if self.writer is not None:
            self.writer.on_ack = lambda: loop.call_soon_threadsafe(self._settled.set)
            self._confirmer = loop.create_task(self._confirm(self.writer), name="confirmer")

    async def _confirm(self, writer: BatchWriter) -> None:
        while True:
            await self._settled.wait()
            self._settled.clear()
            for live in list(self.sessions.values()):
                if live.unstored:
                    live.confirm_stored(writer)

    def _check_capacity(self) -> None:
        """Refuse a session beyond the measured capacity (``max_sessions``).

        Raises:
            CapacityError: When ``max_sessions`` sessions are live.
        """
        if len(self.sessions) >= self.settings.max_sessions:
            raise CapacityError(
                f"the server is full: {len(self.sessions)} live sessions, the most it runs at "
                f"50 Hz is {self.settings.max_sessions}; retry in a minute",
                retry_after=CAPACITY_RETRY_AFTER,
            )

    async def create(self, config: SessionConfig, *, show_panel: bool | None = None) -> LiveSession:
        """Create, log and start a session (its 3-D view starts in a worker thread).

        Args:
            config: The session.
            show_panel: Show viser's developer panel in its 3-D view (None: the setting
                ``view_panel``; study sessions should pass False).

        Raises:
            CapacityError: When ``max_sessions`` sessions are live.
        """
        self._check_capacity()
        session_id = secrets.token_hex(16)
        recorder = SessionRecorder(self.writer, session_id) if self.writer is not None else None
        live = LiveSession(
            session_id,
            config,
            recorder=recorder,
            view=self.view,
            pause_when_disconnected=self.settings.pause_when_disconnected,
        )
        if self.view is not None and self.view.enabled and live._scene.bodies:
            live.has_view = await asyncio.to_thread(
                self.view.open, session_id, config, show_panel=show_panel
            )
        self.sessions[session_id] = live
        gc.freeze()  # the session's task, learner and buffers live as long as it: never walk them
        self._start(live)
        return live

    def _start(self, live: LiveSession) -> None:
        """Tick ``live`` with the other sessions of its period."""
        dt = live.session.task.spec.dt
        ticker = self.tickers.get(dt)
        if ticker is None:
            ticker = self.tickers[dt] = Ticker(dt)
        live.start(ticker)

    def get(self, session_id: str) -> LiveSession | None:
        """A live session by id."""
        return self.sessions.get(session_id)

    async def resume(self, logged: LoggedSession) -> LiveSession | None:
        """Bring a logged session that is not live (server restart, idle close) back to life.

        The session is rebuilt from its seed and logged inputs (:func:`rebuild`), so it goes on
        exactly where its log ends. Finished sessions and study sessions (their flow starts a
        condition anew) are not resumed.

        Raises:
            CapacityError: When ``max_sessions`` sessions are live.
        """
        if logged.status == "finished" or logged.meta.get("study_id") is not None:
            return None
        async with self._resume_lock:
            live = self.sessions.get(logged.session_id)
            if live is not None:
                return live
            self._check_capacity()
            session, rerun = await asyncio.to_thread(
                rebuild, logged.config, logged.inputs, len(logged.episodes)
            )
            if session.is_finished:
                return None
            logged_costs = tuple(c for _, c, _ in logged.episodes)
            if rerun.costs != logged_costs:
                log.warning("session %s: rebuilt costs differ from the log", logged.session_id)
            recorder = (
                SessionRecorder(self.writer, logged.session_id) if self.writer is not None else None
            )
            live = LiveSession(
                logged.session_id,
                logged.config,
                recorder=recorder,
                view=self.view,
                pause_when_disconnected=self.settings.pause_when_disconnected,
                session=session,
                stored_seq=max((i.seq for i in logged.inputs), default=0),
            )
            if self.view is not None and self.view.enabled and live._scene.bodies:
                live.has_view = await asyncio.to_thread(
                    self.view.open, logged.session_id, logged.config
                )
            self.sessions[logged.session_id] = live
            gc.freeze()
            self._start(live)
            log.info("resumed session %s at episode %d", logged.session_id, session.i_episode)
            return live

    async def close(self, session_id: str, status: str = "closed") -> None:
        """Stop a session, close its view and mark it in the log."""
        live = self.sessions.pop(session_id, None)
        if live is None:
            return
        await live.stop()
        if self.view is not None:
            await asyncio.to_thread(self.view.close, session_id)
        if live.recorder is not None:
            live.recorder.close("finished" if live.session.is_finished else status)

    async def close_all(self) -> None:
        """Stop every session (graceful shutdown)."""
        if self.writer is not None:
            self.writer.on_ack = None  # the loop may be gone when the last batches settle
        for task in (self._janitor, self._confirmer):
            if task is not None:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
        for session_id in list(self.sessions):
            await self.close(session_id)
        for ticker in self.tickers.values():
            await ticker.stop()

    async def _sweep(self) -> None:
        while True:
            s = self.settings
            await asyncio.sleep(min(30.0, s.idle_timeout, s.free_idle_timeout))
            now = time.monotonic()
            for session_id, live in list(self.sessions.items()):
                idle = now - live.last_connected
                limit = live.idle_timeout if live.idle_timeout is not None else s.idle_timeout
                if not live.connections and idle > limit:
                    log.info("closing idle session %s", session_id)
                    await self.close(session_id, "idle")
