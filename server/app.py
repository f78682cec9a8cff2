"""FastAPI app factory: REST for sessions, the teach websocket, the pages, and the lifespan.

The lifespan opens the database (and its background writer), the 3-D view hub and the session
manager, and on shutdown stops the sessions and flushes every queued row to disk.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import secrets
import sys
import time
from collections import deque
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import (
    Depends,
    FastAPI,
    HTTPException,
    Request,
    Response,
    WebSocket,
    WebSocketDisconnect,
)
from fastapi.responses import FileResponse, HTMLResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field, StrictBool, ValidationError
from sqlalchemy import Engine

import coachlab.web
from coachlab import __version__
from coachlab.server.auth import (
    AUTH_ERRORS,
    AdminAuth,
    ErrorOut,
    build_auth_router,
    may_reach_session,
    session_access,
)
from coachlab.server.calibration import build_router as build_calibration_router
from coachlab.server.calibration import calibrated
from coachlab.server.experiments import ExperimentService
from coachlab.server.experiments import build_router as build_experiments_router
from coachlab.server.free_sessions import FreeSessions
from coachlab.server.manager import (
    MAX_OUTBOX,
    CapacityError,
    Connection,
    LiveSession,
    SessionManager,
)
from coachlab.server.openapi import JsonFloat, JsonInt, install_openapi
from coachlab.server.protocol import (
    CLOSE_INTERNAL,
    CLOSE_POLICY,
    CLOSE_SESSION_ENDED,
    CLOSE_TOO_BIG,
    CLOSE_UNKNOWN_SESSION,
    MAX_CLIENT_INT,
    ControlMsg,
    ErrorMsg,
    KeyMsg,
    PingMsg,
    PongMsg,
    client_adapter,
)
from coachlab.server.rootpath import RootPathPages, normalize_root
from coachlab.server.security import install_security, origin_allowed, public_base
from coachlab.server.settings import Settings
from coachlab.server.studies import install_studies
from coachlab.server.view import ViewHub, install_view_routes
from coachlab.sims.registry import check_name, is_gym, make, task_names
from coachlab.storage.calibrations import get_calibration
from coachlab.storage.db import open_engine
from coachlab.storage.recorder import load_session
from coachlab.storage.studies import run_for_session
from coachlab.storage.writer import BatchWriter
from coachlab.teaching.episodes import BACKEND_ENV, KernelNotCached, warm_kernel
from coachlab.teaching.events import Control, KeyDown, KeyUp
from coachlab.teaching.session import AGENTS, SessionConfig

log = logging.getLogger(__name__)

WEB_DIR = Path(coachlab.web.__file__).parent


def available_tasks() -> list[str]:
    """Registered tasks whose module is importable (others land later)."""
    import importlib  # noqa: PLC0415

    from coachlab.sims.registry import module_of  # noqa: PLC0415

    out = []
    for name in task_names():
        module_name = module_of(name)
        try:
            importlib.import_module(module_name or "")
        except ImportError:
            continue
        out.append(name)
    return out


#: How long a row the database refused keeps ``/api/health`` at "degraded" [s].
DEGRADED_FOR = 600.0


def health_report(writer: BatchWriter, now: float | None = None) -> tuple[str, list[str]]:
    """How the session log is doing.

    Returns:
        ``(status, problems)``: ok, degraded (rows refused lately, database unreachable) or
        failing (logging stopped), and what is wrong, in words.
    """
    now = time.time() if now is None else now
    problems = []
    if writer.error is not None:
        problems.append(f"session logging stopped: {writer.error}")
    if writer.retrying is not None:
        problems.append(f"database unreachable, retrying ({writer.backlog} rows waiting)")
    if writer.last_failure_at is not None and now - writer.last_failure_at < DEGRADED_FOR:
        problems.append(
            f"{writer.n_errors} rows could not be written; the last "
            f"{now - writer.last_failure_at:.0f} s ago (see the server log)"
        )
    if not writer.is_alive:
        return "failing", problems
    return ("degraded" if problems else "ok"), problems


async def health(request: Request, response: Response) -> dict[str, Any]:
    """``GET /api/health``: the server and its session log (503 once logging has stopped)."""
    manager: SessionManager = request.app.state.manager
    writer: BatchWriter = request.app.state.writer
    status, problems = health_report(writer)
    if status == "failing":
        response.status_code = 503  # logging has stopped: take this server out of service
    return {
        "status": status,
        "problems": problems,
        "version": __version__,
        "live_sessions": len(manager.sessions),
        "db_backlog": writer.backlog,
        "db_errors": writer.n_errors,
        "db_last_error_at": writer.last_failure_at,
        "db_retrying": writer.retrying,
        "db_writer_alive": writer.is_alive,
        "db_writer_deaths": writer.n_deaths,
        "viser": request.app.state.settings.viser and request.app.state.view.error is None,
    }


class SessionCreate(BaseModel):
    """Body of ``POST /api/sessions``."""

    model_config = ConfigDict(extra="forbid")

    task: str = "cartpole"
    agent: Literal["coach", "sequential", "simultaneous", "robust"] = "coach"
    mode: Literal["teach", "teleop"] = "teach"
    seed: Annotated[JsonInt, Field(ge=0, le=MAX_CLIENT_INT)] | None = Field(
        default=None,
        description="Random seed (0 ... 2**31 - 1, the log's integer range); None picks one.",
    )
    max_episodes: Annotated[JsonInt, Field(ge=1)] | None = None
    max_steps: Annotated[JsonInt, Field(ge=1)] | None = Field(
        default=None, description="Episode horizon override."
    )
    n_coach_episodes: Annotated[JsonInt, Field(ge=0)] | None = None
    credit_low: Annotated[JsonFloat, Field(ge=0, le=2)] | None = Field(
        default=None, description="Shortest assumed reaction delay [s] (0.2)."
    )
    credit_high: Annotated[JsonFloat, Field(ge=0, le=2)] | None = Field(
        default=None, description="Longest assumed reaction delay [s] (0.6)."
    )
    immediate_credit: StrictBool = Field(
        default=False,
        description="Credit corrections to the current step (a simulated teacher with no delay).",
    )
    normalised_model: StrictBool | None = Field(
        default=None,
        description="COACH's human model moves beta of the way to each correction (true, the "
        "live default) or takes the paper's Alg. 3 step (false).",
    )
    keys_at_seen_state: StrictBool | None = Field(
        default=None,
        description="Read a state-dependent key in the state of the frame it was pressed about "
        "(true, the default) or on arrival (false).",
    )
    credit_wall_clock: StrictBool | None = Field(
        default=None,
        description="The credit window is a reaction time in wall-clock seconds, scaled by the "
        "session's speed (true, the default) or in session time at any speed (false).",
    )
    credit_at_shown_frame: StrictBool | None = Field(
        default=None,
        description="Count a correction's credit back from the frame on screen at the press "
        "(true, the default) or from the step the key arrived at (false).",
    )
    step_adaptation: StrictBool | None = Field(
        default=None,
        description="COACH's steps shrink where corrections keep flipping and grow back where "
        "they agree (Rprop-style); null: the task's default (on for the pendulum only).",
    )
    calibration_id: str | None = Field(
        default=None,
        max_length=32,
        description="A completed delay calibration (POST /api/sessions/{id}/calibration) whose "
        "estimate sets the credit instead of the 0.2-0.6 s window.",
    )


class SessionCreated(BaseModel):
    """Answer of ``POST /api/sessions``."""

    session_id: str
    ws_path: str
    teach_url: str


class SessionPublic(BaseModel):
    """Answer of ``GET /api/sessions/{id}``."""

    session_id: str
    task: str
    agent: str
    mode: str
    seed: int
    status: str
    is_live: bool
    episode: int
    step: int | None
    is_paused: bool | None
    n_connections: int
    costs: list[float]
    config: dict[str, Any]


_COMPILE = (
    "import sys\n"
    "from coachlab.sims.registry import make\n"
    "from coachlab.teaching.episodes import warm_kernel\n"
    "for name in sys.argv[1:]:\n"
    "    warm_kernel(make(name))\n"
)


def _load_cached() -> list[str]:
    """Load every task's kernel this process or numba's disk cache holds; the tasks left.

    Loading (about 0.1 s a task once numba is imported) needs no child; only the tasks whose
    kernels would have to be compiled are returned.
    """
    missing = []
    for name in task_names():
        try:
            warm_kernel(make(name), may_compile=False)
        except KernelNotCached:
            missing.append(name)
        except Exception:  # a kernel that cannot compile leaves its sessions on numpy
            log.exception("loading the compiled kernel of %s failed", name)
    return missing


async def _warm_kernels() -> list[str]:
    """Load every task's compiled kernel here, compiling in a child process what must be.

    Runs in the background after start-up (the server answers meanwhile); returns the tasks
    whose kernels the child compiled. A live session steps with numpy until its task's kernel
    is loaded, then compiled (the same bits either way).

    Kernels already in this process or in numba's disk cache are loaded in a thread. Any other
    is compiled by a child process into the disk cache first (compiling holds a process's GIL
    for seconds, which would starve this event loop's ticks: the first ticks of a session would
    stall), then loaded from it. Skipped when ``COACHLAB_KERNEL=numpy`` asks for numpy.
    """
    if os.environ.get(BACKEND_ENV, "auto") == "numpy":
        return []
    start = time.perf_counter()
    missing = await asyncio.to_thread(_load_cached)
    if missing:
        child = await asyncio.create_subprocess_exec(
            sys.executable, "-c", _COMPILE, *missing,
            stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.DEVNULL,
        )  # fmt: skip
        try:
            await child.wait()
        except asyncio.CancelledError:
            child.kill()
            raise
        for name in missing:
            try:
                await asyncio.to_thread(warm_kernel, make(name))
            except Exception:  # a kernel that cannot compile leaves its sessions on numpy
                log.exception("warming the compiled kernel of %s failed", name)
    log.info(
        "compiled kernels warm in %.2f s (compiled in a child: %s)",
        time.perf_counter() - start,
        ", ".join(missing) or "none",
    )
    return missing


def create_app(settings: Settings | None = None) -> FastAPI:  # noqa: C901 - closures
    """Build the application (settings default to the environment's)."""
    settings = settings or Settings()

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        engine: Engine = await asyncio.to_thread(open_engine, settings.resolved_database_url())
        writer = BatchWriter(engine)
        view = ViewHub(
            enabled=settings.viser,
            max_views=settings.max_sessions,
            rate_hz=settings.view_rate_hz,
            show_panel=settings.view_panel,
        )
        view.start()
        manager = SessionManager(settings, writer, view)
        manager.start()
        experiments = ExperimentService(engine, settings)
        await asyncio.to_thread(experiments.start)
        app.state.engine, app.state.writer = engine, writer
        app.state.view, app.state.manager = view, manager
        app.state.experiments = experiments
        warming = asyncio.create_task(_warm_kernels())
        # Done: every compiled kernel is loaded (benchmarks wait); its result names the tasks
        # whose kernels had to be compiled.
        app.state.warming = warming
        try:
            yield
        finally:
            warming.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await warming
            await asyncio.to_thread(experiments.close)
            await manager.close_all()
            await asyncio.to_thread(writer.close)
            await asyncio.to_thread(view.stop)
            engine.dispose()

    root = normalize_root(settings.root_path)
    app = FastAPI(title="coachlab", version=__version__, lifespan=lifespan)
    app.state.settings = settings
    app.state.auth = AdminAuth(app, settings)
    app.state.free_sessions = FreeSessions(settings)
    install_security(app, settings, WEB_DIR)
    install_openapi(app)
    app.add_middleware(RootPathPages, root=root)  # routing and pages' links under the prefix
    app.mount("/static", StaticFiles(directory=WEB_DIR / "static"), name="static")
    install_view_routes(app)  # the 3-D views, forwarded: /view/{session}/ and its websocket
    app.include_router(build_auth_router())
    # Studies; sets app.state.session_guard, which the session endpoints below consult.
    install_studies(app, settings)
    app.include_router(build_experiments_router())
    app.include_router(build_calibration_router())

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    async def landing() -> FileResponse:
        return FileResponse(WEB_DIR / "index.html")

    @app.get("/teach/{session_id}", response_class=HTMLResponse, include_in_schema=False)
    async def teach_page(session_id: str) -> FileResponse:
        return FileResponse(WEB_DIR / "teach.html")

    app.add_api_route(
        "/api/health",
        health,
        methods=["GET"],
        responses={503: {"description": "Session logging has stopped (same body)."}},
    )

    @app.get("/api/tasks")
    async def tasks() -> dict[str, Any]:
        return {
            "tasks": available_tasks(),
            "agents": list(AGENTS),
            "modes": ["teach", "teleop"],
            "free_sessions": settings.free_sessions,
        }

    @app.post(
        "/api/sessions",
        status_code=201,
        responses={
            **AUTH_ERRORS,
            403: {"model": ErrorOut, "description": "Free sessions are off on this server."},
            429: {
                "model": ErrorOut,
                "description": "This client holds its most free sessions, or too many failed "
                "credentials.",
            },
            503: {"model": ErrorOut, "description": "No free session slot left."},
        },
    )
    async def create_session(body: SessionCreate, request: Request) -> SessionCreated:
        """Start a free session (who may: ``COACHLAB_FREE_SESSIONS``; see free_sessions.py)."""
        if not is_gym(body.task) and body.task not in available_tasks():
            raise HTTPException(
                422,
                f"unknown task {body.task!r}; known: {available_tasks()}, or "
                "gym:ENV_ID (a Gymnasium env with a Box action space)",
            )
        try:
            await asyncio.to_thread(check_name, body.task)
        except ValueError as exc:
            raise HTTPException(422, str(exc)) from exc
        extra: dict[str, Any] = {}
        if body.calibration_id is not None:
            row = await asyncio.to_thread(get_calibration, app.state.engine, body.calibration_id)
            extra = calibrated(row)
            if not extra:
                raise HTTPException(
                    422, f"calibration_id: no usable calibration {body.calibration_id!r}"
                )
        config = _session_config(body, settings, extra)
        manager: SessionManager = app.state.manager
        free: FreeSessions = app.state.free_sessions
        async with free.slot(request, manager) as made:
            live = await _create_live(manager, config)
            live.idle_timeout = settings.free_idle_timeout
            made.append(live.id)
        return SessionCreated(
            session_id=live.id,
            ws_path=f"/ws/teach/{live.id}",
            teach_url=f"{public_base(request)}/teach/{live.id}",
        )

    @app.get(
        "/api/sessions/{session_id}",
        dependencies=[Depends(session_access)],
        responses={404: {"model": ErrorOut, "description": "No session with this id."}},
    )
    async def get_session(session_id: str) -> SessionPublic:
        manager: SessionManager = app.state.manager
        live = manager.get(session_id)
        if live is not None:
            s = live.session
            return SessionPublic(
                session_id=live.id,
                task=live.config.task,
                agent=live.config.agent,
                mode=s.mode,
                seed=live.config.seed,
                status="finished" if s.is_finished else "live",
                is_live=True,
                episode=s.i_episode,
                step=s.step,
                is_paused=s.is_paused,
                n_connections=len(live.connections),
                costs=list(s.costs),
                config=live.config.to_dict(),
            )
        logged = await asyncio.to_thread(load_session, app.state.engine, session_id)
        if logged is None:
            raise HTTPException(404, f"no session {session_id!r}")
        return SessionPublic(
            session_id=logged.session_id,
            task=logged.config.task,
            agent=logged.config.agent,
            mode=logged.config.mode,
            seed=logged.config.seed,
            status=logged.status,
            is_live=False,
            episode=len(logged.episodes),
            step=None,
            is_paused=None,
            n_connections=0,
            costs=[c for _, c, _ in logged.episodes],
            config=logged.config.to_dict(),
        )

    @app.websocket("/ws/teach/{session_id}")
    async def teach_socket(ws: WebSocket, session_id: str) -> None:
        if not origin_allowed(ws):
            # Refused before the handshake completes (the browser sees HTTP 403).
            await ws.close(CLOSE_POLICY, "origin not allowed")
            return
        manager: SessionManager = app.state.manager
        live = None
        if await may_reach_session(ws, session_id):
            live = manager.get(session_id) or await _resumed(app, session_id)
        await ws.accept()
        if live is None:
            await ws.close(CLOSE_UNKNOWN_SESSION, "unknown session")
            return
        await serve_connection(ws, live, settings)

    return app


def _session_config(
    body: SessionCreate, settings: Settings, calibration: dict[str, Any] | None = None
) -> SessionConfig:
    """The session configuration a ``POST /api/sessions`` body asks for (422 if invalid)."""
    extra: dict[str, Any] = dict(calibration or {})
    if body.n_coach_episodes is not None:
        extra["n_coach_episodes"] = body.n_coach_episodes
    for name in (
        "credit_low", "credit_high", "normalised_model", "keys_at_seen_state",
        "credit_wall_clock", "credit_at_shown_frame", "step_adaptation",
    ):  # fmt: skip
        if getattr(body, name) is not None:
            extra[name] = getattr(body, name)
    if body.immediate_credit:
        extra["immediate_credit"] = True
    try:
        return SessionConfig(
            task=body.task,
            agent=body.agent,
            mode=body.mode,
            seed=secrets.randbelow(2**31) if body.seed is None else body.seed,
            max_episodes=body.max_episodes,
            max_steps=body.max_steps,
            sample_every=settings.sample_every,
            **extra,
        )
    except ValueError as exc:
        raise HTTPException(422, str(exc)) from exc


async def _create_live(manager: SessionManager, config: SessionConfig) -> LiveSession:
    """Start a session, or 503 (with ``Retry-After`` when the server is at capacity)."""
    try:
        return await manager.create(config)
    except CapacityError as exc:
        headers = {"Retry-After": str(exc.retry_after)}
        raise HTTPException(503, str(exc), headers=headers) from exc
    except RuntimeError as exc:
        raise HTTPException(503, str(exc)) from exc


async def _resumed(app: FastAPI, session_id: str) -> LiveSession | None:
    """A logged session that is not live, rebuilt from its log (None: unknown or finished)."""
    logged = await asyncio.to_thread(load_session, app.state.engine, session_id)
    if logged is None:
        return None
    manager: SessionManager = app.state.manager
    is_free = await asyncio.to_thread(run_for_session, app.state.engine, session_id) is None
    if is_free:
        try:
            app.state.free_sessions.check_capacity(manager)
        except HTTPException:
            log.warning("cannot resume free session %s: no free slot left", session_id)
            return None
    try:
        live = await manager.resume(logged)
    except RuntimeError:
        log.warning("cannot resume session %s: the server is full", session_id)
        return None
    if live is not None and is_free:
        live.idle_timeout = app.state.settings.free_idle_timeout
    return live


async def _sender(conn: Connection) -> None:
    """Send a connection's reliable messages, then its newest state, whenever woken."""
    while not conn.is_closed:
        await conn.wake.wait()
        conn.wake.clear()
        while conn.outbox and not conn.is_closed:
            await conn.ws.send_text(conn.outbox.popleft())
        if conn.latest_frame is not None and not conn.is_closed:
            picture, conn.latest_frame = conn.latest_frame, None
            await conn.ws.send_text(picture)
        if conn.latest is not None and not conn.is_closed:
            text, conn.latest = conn.latest, None
            await conn.ws.send_text(text)
            conn.n_sent_states += 1


class _RateLimiter:
    """Token bucket (burst 2 s worth) plus a one-second window to detect floods."""

    def __init__(self, rate: float, flood_factor: float) -> None:
        self.rate = rate
        self.tokens = 2 * rate
        self.last = time.monotonic()
        self.window: deque[float] = deque()
        self.flood_limit = rate * flood_factor

    def allow(self) -> tuple[bool, bool]:
        """(allowed, is_flood) for one more message now."""
        now = time.monotonic()
        self.tokens = min(2 * self.rate, self.tokens + (now - self.last) * self.rate)
        self.last = now
        self.window.append(now)
        while self.window and self.window[0] < now - 1.0:
            self.window.popleft()
        if len(self.window) > self.flood_limit:
            return False, True
        if self.tokens < 1.0:
            return False, False
        self.tokens -= 1.0
        return True, False


def _error(conn: Connection, code: str, message: str) -> None:
    conn.send_reliable(ErrorMsg(code=code, message=message).model_dump_json())


def _dispatch(live: LiveSession, conn: Connection, text: str) -> None:
    """Parse one text frame and feed it to the session (errors go back to the client)."""
    try:
        data = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError):
        # RecursionError: nesting deeper than the parser's stack ("[" * 4000 fits in a frame).
        _error(conn, "bad_json", "frames must be JSON text (objects nested at most a few deep)")
        return
    if not isinstance(data, dict) or data.get("type") not in ("key", "control", "ping"):
        kind = data.get("type") if isinstance(data, dict) else None
        _error(conn, "unknown_type", f"unknown message type {kind!r}; expected key, control, ping")
        return
    try:
        msg = client_adapter.validate_python(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"][1:]) or "message"
        _error(conn, "invalid", f"{data['type']}: {where}: {first['msg']}")
        return
    now = time.time()
    if isinstance(msg, KeyMsg):
        cls = KeyDown if msg.action == "down" else KeyUp
        live.handle(cls(msg.key, msg.client_time, msg.frame_id, now), origin=conn)
    elif isinstance(msg, ControlMsg):
        if msg.action in live.locked_controls:
            _error(conn, "forbidden", f"control {msg.action!r} is fixed for this session")
            return
        live.handle(Control(msg.action, msg.value, now, "client"), origin=conn)
    elif isinstance(msg, PingMsg):
        conn.send_reliable(PongMsg(client_time=msg.client_time, server_time=now).model_dump_json())


async def _drain(
    ws: WebSocket,
    receive: asyncio.Future[Any],
    live: LiveSession,
    conn: Connection,
    settings: Settings,
) -> None:
    """Handle the frames a departing client sent before it went (its keys must not be lost)."""
    try:
        while True:
            message = await asyncio.wait_for(receive, 1.0)
            if message["type"] == "websocket.disconnect":
                return
            text = message.get("text")
            if text is not None and len(text) <= settings.max_message_bytes:
                _dispatch(live, conn, text)
            receive = asyncio.ensure_future(ws.receive())
    except Exception:  # noqa: BLE001 - the socket is gone: whatever arrived has been handled
        receive.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await receive


async def serve_connection(ws: WebSocket, live: LiveSession, settings: Settings) -> None:
    """Run one viewer: receive frames into events until it leaves; the session carries on."""
    conn = Connection(ws)
    live.attach(conn)
    sender = asyncio.get_running_loop().create_task(_sender(conn))
    limiter = _RateLimiter(settings.max_messages_per_second, settings.flood_factor)
    close_code: int | None = None
    reason = ""
    try:
        while True:
            receive = asyncio.ensure_future(ws.receive())
            done, _ = await asyncio.wait({receive, sender}, return_when=asyncio.FIRST_COMPLETED)
            if sender in done:
                if not sender.cancelled() and sender.exception() is not None:
                    log.info("session %s: send failed: %s", live.id, sender.exception())
                else:  # the server closed the session (withdrawn, deleted, idle, shutdown)
                    close_code, reason = CLOSE_SESSION_ENDED, "the session was closed"
                await _drain(ws, receive, live, conn, settings)
                break
            message = receive.result()
            if message["type"] == "websocket.disconnect":
                break
            text = message.get("text")
            if text is None:
                data = message.get("bytes") or b""
                if len(data) > settings.max_message_bytes:
                    close_code, reason = CLOSE_TOO_BIG, "frame too large"
                    break
                _error(conn, "binary", "binary frames are not supported; send JSON text")
                continue
            if len(text) > settings.max_message_bytes or (
                len(text.encode()) > settings.max_message_bytes
            ):
                close_code, reason = CLOSE_TOO_BIG, "frame too large"
                break
            allowed, is_flood = limiter.allow()
            if is_flood:
                close_code, reason = CLOSE_POLICY, "message flood"
                break
            if not allowed:
                _error(conn, "rate_limited", "too many messages; slow down")
                continue
            _dispatch(live, conn, text)
            if len(conn.outbox) > MAX_OUTBOX:
                close_code, reason = CLOSE_POLICY, "client does not read its messages"
                break
    except WebSocketDisconnect:
        pass
    except Exception as exc:  # noqa: BLE001 - close cleanly (if still open), keep the session
        # Starlette raises RuntimeError once the socket is gone (then the close is a no-op);
        # anything else is a bug handling one frame.
        log.info("session %s: connection ended: %r", live.id, exc)
        close_code, reason = CLOSE_INTERNAL, "internal error"
    finally:
        live.detach(conn)
        sender.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await sender
        if close_code is not None:
            with contextlib.suppress(Exception):
                await ws.close(close_code, reason)
