"""Study routers: researcher REST and pages, the participant flow, exports, the live dashboard.

:func:`install_studies` adds everything to an app built by
:func:`~coachlab.server.app.create_app` and sets ``app.state.session_guard``, the hook the teach
websocket and the session REST call before serving a session: sessions of a study are reachable
only with the researcher's credentials or the invite token of the participant who runs them
(anything else looks exactly like an unknown session). Free sessions are not affected.

Status codes: 401 no or bad researcher credentials, 403 a participant token on a researcher
endpoint or a closed study, 404 unknown ids (only after authentication, so nobody learns which
ids exist), 409 a request that contradicts the current state (duplicate name, running sessions,
wrong step), 410 an expired invite, 413 an oversized body, 422 invalid input naming the field.
"""

from __future__ import annotations

import asyncio
import html
import io
import json
import logging
import re
import tempfile
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import replace
from pathlib import Path
from typing import Any, Literal, TypeVar

from fastapi import APIRouter, FastAPI, HTTPException, Request
from fastapi.responses import (
    FileResponse,
    HTMLResponse,
    JSONResponse,
    RedirectResponse,
    Response,
    StreamingResponse,
)
from limits import RateLimitItemPerMinute
from limits.storage import MemoryStorage
from limits.strategies import MovingWindowRateLimiter
from pydantic import BaseModel, ConfigDict, Field
from starlette.requests import HTTPConnection

import coachlab.web
from coachlab.server import calibration
from coachlab.server.auth import (
    AUTH_ERRORS,
    PARTICIPANT_COOKIE,
    AdminAuth,
    ErrorOut,
    is_token_shaped,
    participant_token,
)
from coachlab.server.calibration import CalibrationPublic, calibrated
from coachlab.server.security import client_key, public_base
from coachlab.server.settings import Settings
from coachlab.storage import calibrations as cal
from coachlab.storage import export as exports
from coachlab.storage import studies as st
from coachlab.storage import users
from coachlab.storage.models import ParticipantRow, StudyRow, StudyRunRow
from coachlab.teaching.events import Control, ControlLogged, EpisodeEnded, FeedbackLogged
from coachlab.teaching.latin import participant_seed

log = logging.getLogger(__name__)

WEB_DIR = Path(coachlab.web.__file__).parent
#: Largest request body accepted by the study endpoints [bytes].
MAX_BODY = 256 * 1024
#: Largest questionnaire submission [bytes].
MAX_ANSWERS_BODY = 64 * 1024
#: A participant counts as online for this long after their page last polled [s].
ONLINE_WINDOW = 10.0
#: Seed salt of the practice session (conditions use their position + 1).
PRACTICE_SALT = 1000

T = TypeVar("T")

_ERR = {"model": ErrorOut}
#: Documented answers of the researcher endpoints (see the module docstring).
STUDY_ERRORS: dict[int | str, dict[str, Any]] = {
    **AUTH_ERRORS,
    404: {**_ERR, "description": "Unknown (or not your) study, participant or session."},
    409: {**_ERR, "description": "Contradicts the current state."},
    413: {**_ERR, "description": "Request body too large."},
    422: {**_ERR, "description": "Invalid input (the message names the field)."},
}
#: Documented answers of the participant endpoints.
PARTICIPANT_ERRORS: dict[int | str, dict[str, Any]] = {
    401: {**_ERR, "description": "No invite token."},
    403: {**_ERR, "description": "The study is closed."},
    404: {**_ERR, "description": "Unknown, withdrawn or replaced invite token."},
    409: {**_ERR, "description": "Not possible at the current step."},
    410: {**_ERR, "description": "The invite link expired."},
    413: {**_ERR, "description": "Request body too large."},
    422: {**_ERR, "description": "Invalid input (the message names the field)."},
    429: AUTH_ERRORS[429],
}
ZIP = {200: {"description": "A zip archive.", "content": {"application/zip": {}}}}


# --------------------------------------------------------------------------- API models


class ParticipantsCreate(BaseModel):
    """Body of ``POST /api/studies/{id}/participants``."""

    model_config = ConfigDict(extra="forbid")

    n: int = Field(default=1, ge=1, le=st.MAX_NEW_PARTICIPANTS)
    labels: list[str] | None = None


class StudyPatch(BaseModel):
    """Body of ``PATCH /api/studies/{id}``."""

    model_config = ConfigDict(extra="forbid")

    status: Literal["open", "closed"]


class Consent(BaseModel):
    """Body of ``POST /api/participant/consent``."""

    model_config = ConfigDict(extra="forbid")

    agree: bool


class Advance(BaseModel):
    """Body of ``POST /api/participant/advance``."""

    model_config = ConfigDict(extra="forbid")

    skip: bool = False
    """Skip the practice (when the study allows it)."""


class Withdraw(BaseModel):
    """Body of ``POST /api/participant/withdraw``."""

    model_config = ConfigDict(extra="forbid")

    confirm: bool


# --------------------------------------------------------------------------- helpers


def _study_public(row: StudyRow, counts: dict[str, int] | None = None) -> dict[str, Any]:
    d = st.definition_of(row)
    return {
        "id": row.id,
        "name": row.name,
        "status": row.status,
        "created_at": row.created_at,
        "updated_at": row.updated_at,
        "seed": row.seed,
        "tasks": d.tasks,
        "conditions": [c.name for c in d.conditions],
        "counterbalance": d.counterbalance,
        "participants": counts if counts is not None else None,
        "definition": row.definition,
        "source": row.source,
        "open_link": f"/s/{row.id}" if d.recruitment is not None else None,
        # What in the valid definition will probably not work as meant (the CLI's warnings).
        "advisories": d.advisories(),
    }


def _participant_public(p: ParticipantRow, d: st.StudyDefinition) -> dict[str, Any]:
    step = st.current_step(d, p)
    return {
        "id": p.id,
        "label": p.label,
        "i_participant": p.i_participant,
        "order": p.order,
        "status": p.status,
        "i_step": p.i_step,
        "n_steps": len(st.flow(d, p.order)),
        "step": step.to_dict(),
        "created_at": p.created_at,
        "expires_at": p.expires_at,
        "consented_at": p.consented_at,
        "completed_at": p.completed_at,
        "step_started_at": p.step_started_at,
        "external_id": p.external_id,
        "external_study_id": p.external_study_id,
        "external_session_id": p.external_session_id,
        "completion_code": p.completion_code,
    }


async def _db(fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
    """Run a blocking storage call in a worker thread, mapping study errors to HTTP errors."""
    try:
        return await asyncio.to_thread(fn, *args, **kwargs)
    except st.DefinitionError as exc:
        raise _DefinitionHTTP(exc) from None
    except st.StudyError as exc:
        raise HTTPException(exc.status, str(exc)) from None


class _DefinitionHTTP(HTTPException):
    def __init__(self, exc: st.DefinitionError) -> None:
        super().__init__(422, str(exc))
        self.errors = [{"path": e.path, "message": e.message, "line": e.line} for e in exc.errors]


async def _body(request: Request, limit: int = MAX_BODY) -> bytes:
    """The request body, refusing more than ``limit`` bytes with 413."""
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise HTTPException(413, f"request body too large (at most {limit // 1024} KiB)")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise HTTPException(413, f"request body too large (at most {limit // 1024} KiB)")
        chunks.append(chunk)
    return b"".join(chunks)


async def _json_body(request: Request, model: type[T], limit: int = MAX_BODY) -> T:
    raw = await _body(request, limit)
    try:
        data = json.loads(raw or b"{}")
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise HTTPException(422, "body must be JSON") from None
    try:
        return model.model_validate(data)  # type: ignore[attr-defined, no-any-return]
    except Exception as exc:  # pydantic.ValidationError
        errors = getattr(exc, "errors", lambda: [])()
        if errors:
            first = errors[0]
            where = ".".join(str(p) for p in first["loc"]) or "body"
            raise HTTPException(422, f"{where}: {first['msg']}") from None
        raise HTTPException(422, str(exc)) from None


def _zip_response(
    write: Callable[[Any], Any], filename: str, *, prelude: Callable[[], Awaitable[None]]
) -> Callable[[], Awaitable[StreamingResponse]]:
    async def respond() -> StreamingResponse:
        await prelude()
        spool = tempfile.SpooledTemporaryFile(max_size=32 * 2**20)  # noqa: SIM115 - closed below
        try:
            await asyncio.to_thread(write, spool)
        except Exception:
            spool.close()
            raise
        spool.seek(0)

        async def chunks() -> AsyncIterator[bytes]:
            try:
                while True:
                    data = await asyncio.to_thread(spool.read, 2**20)
                    if not data:
                        break
                    yield data
            finally:
                spool.close()

        return StreamingResponse(
            chunks(),
            media_type="application/zip",
            headers={"Content-Disposition": f'attachment; filename="{filename}"'},
        )

    return respond


def plural(n: int, word: str) -> str:
    """``1 episode``, ``2 episodes``."""
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


def block_label(d: st.StudyDefinition, step: st.Step, n_conditions: int) -> str:
    """What a participant sees as a teaching block's name.

    The researcher's label, or a neutral "Practice" / "Part 2 of 3": never the condition's or
    the agent's name.
    """
    if step.kind == "practice":
        return (d.practice.label if d.practice is not None else "") or "Practice"
    if step.condition is None:
        return ""
    return d.condition(step.condition).label or f"Part {step.position + 1} of {n_conditions}"


# --------------------------------------------------------------------------- pace and clock

#: Controls a study session never takes from the participant (they would change the condition).
FIXED_CONTROLS = frozenset({"speed", "mode", "end_episode"})
#: Controls refused unless the block allows pausing (the clock must stay fair).
PAUSE_CONTROLS = frozenset({"pause", "reset"})

PaceState = Literal["ready", "running", "paused", "stopped"]


class Pacer:
    """Human pace and the fair clock of one study session, fed every event of the live session.

    - **Ready**: the session waits, paused, before every episode (and after a reconnect) until
      the participant presses Space; the page counts 3-2-1 down and then sends ``resume``, the
      only time ``resume`` is accepted. Keys meanwhile reach the session and are logged as not
      applied (reason ``paused``).
    - **Fair clock**: the running time is the session's step count times its step length, so it
      only grows while the session runs: connected (the session pauses when nobody is
      connected) and not paused.
    - **Budget**: at ``minutes`` of running time the session is paused for good, with a
      ``pause`` control of value ``"budget"`` in its log, and the moment is stored on the run
      (``budget_*``). A block of episodes with ``min_minutes`` stops once both are met
      (value ``"complete"``).

    Attributes:
        state: ready, running, paused (by the participant, where allowed) or stopped.
        n_presses: Key presses (downs, not repeats) so far.
        budget_at: ``(server time, frame_id, i_episode, step)`` when the budget ran out.
    """

    def __init__(
        self,
        live: Any,
        tdef: st.TeachingDef,
        on_budget: Callable[[Pacer], None],
    ) -> None:
        self.live = live
        self.tdef = tdef
        self.on_budget = on_budget
        self.dt = float(live.session.task.spec.dt)
        self.state: PaceState = "ready"
        self.n_presses = 0
        self.budget_at: tuple[float, int, int, int] | None = None
        self._is_busy = False
        live.pause_when_disconnected = True  # the clock must not run for an empty room
        live.observers.append(self.observe)
        self._hold("ready")
        live.is_auto_paused = False  # connecting does not start it: Space does

    @property
    def running_s(self) -> float:
        """Connected, unpaused running time so far [s]."""
        return float(self.live.session.frame_id) * self.dt

    @property
    def is_complete(self) -> bool:
        """Whether the block's budget (episodes, minimum time, or minutes) is used."""
        session = self.live.session
        if self.budget_at is not None or session.is_finished:
            return True
        return self.tdef.is_complete(len(session.costs), self.running_s)

    def _lock(self) -> None:
        locked = set(FIXED_CONTROLS)
        if not self.tdef.allow_pause:
            locked |= PAUSE_CONTROLS
        if self.state == "running" or (self.state == "paused" and not self.tdef.allow_pause):
            locked.add("resume")
        if self.state == "stopped":
            locked |= {"pause", "resume", "reset"}
        self.live.locked_controls = frozenset(locked)

    def _hold(self, why: Literal["ready", "budget", "complete"]) -> None:
        """Pause the session from the server side (logged with ``why`` as the value)."""
        self.state = "ready" if why == "ready" else "stopped"
        self._lock()
        self._is_busy = True
        try:
            self.live.handle(Control("pause", why, time.time(), "server"))
        finally:
            self._is_busy = False

    def observe(self, event: Any, effects: list[Any]) -> None:
        """The live session's observer hook: count presses, pace episodes, watch the clock."""
        if self._is_busy:
            return
        for effect in effects:
            if isinstance(effect, FeedbackLogged) and effect.kind == "down":
                if effect.reason != "repeat":
                    self.n_presses += 1
            elif isinstance(effect, ControlLogged):
                self._on_control(effect)
        if self.state == "stopped":
            return
        session = self.live.session
        budget = self.tdef.budget_s()
        if budget is not None and self.running_s >= budget - 1e-9:
            self._stop("budget")
            return
        if any(isinstance(e, EpisodeEnded) for e in effects) and not session.is_finished:
            if self.tdef.min_minutes is not None and self.is_complete:
                self._stop("complete")
            else:
                self._hold("ready")
        elif session.is_finished:
            self.state = "stopped"
            self._lock()

    def _on_control(self, effect: ControlLogged) -> None:
        if self.state == "stopped":
            return
        if effect.action == "resume":
            if effect.source == "server":
                # A reconnect after the auto-pause: wait for Space again.
                self._hold("ready")
            else:
                self.state = "running"
                self._lock()
        elif effect.action == "pause" and effect.source == "client":
            self.state = "paused"
            self._lock()

    def _stop(self, why: Literal["budget", "complete"]) -> None:
        session = self.live.session
        self._hold(why)
        if why == "budget":
            self.budget_at = (time.time(), session.frame_id, session.i_episode, session.step)
        self.on_budget(self)


# --------------------------------------------------------------------------- service


class StudyService:
    """The study side of a running app: access checks, the participant flow, live state.

    The engine, writer and session manager are the app's (opened by its lifespan), looked up on
    ``app.state`` when needed.
    """

    def __init__(self, app: FastAPI, settings: Settings, auth: AdminAuth) -> None:
        self.app = app
        self.settings = settings
        self.auth = auth
        self.last_seen: dict[str, float] = {}
        """Participant id -> when their page last asked for its state [s since the epoch]."""
        self._owners: dict[str, tuple[str, str]] = {}  # session -> (participant, study)
        self._locks: dict[str, asyncio.Lock] = {}
        self._pacers: dict[str, Pacer] = {}
        self._tasks: set[asyncio.Task[None]] = set()
        self.open_link_limiter = MovingWindowRateLimiter(MemoryStorage())
        """New open-link participants per study and client address (``open_link_item``)."""
        self.open_link_item = RateLimitItemPerMinute(settings.open_link_per_minute)

    # ------------------------------------------------------------------ app resources

    @property
    def engine(self) -> Any:
        """The database engine."""
        return self.app.state.engine

    @property
    def manager(self) -> Any:
        """The live session manager."""
        return self.app.state.manager

    def _lock(self, participant_id: str) -> asyncio.Lock:
        # One participant's requests run one at a time (double clicks, two tabs).
        return self._locks.setdefault(participant_id, asyncio.Lock())

    # ------------------------------------------------------------------ access

    async def session_guard(
        self, conn: HTTPConnection, session_id: str, participants: bool = True
    ) -> bool:
        """Whether ``conn`` may reach session ``session_id`` (the app's hook; see module doc).

        ``participants=False``: only the study's researchers (see :func:`session_access`).
        """
        owner = self._owners.get(session_id)
        if owner is None:
            run = await asyncio.to_thread(st.run_for_session, self.engine, session_id)
            if run is None:
                return True  # not a study session
            owner = self._owners[session_id] = (run.participant_id, run.study_id)
        account = await self.auth.maybe_account(conn)
        if account is not None and await self.auth.may_manage(account, owner[1]):
            return True
        token = participant_token(conn)
        if not token or not participants:
            return False
        try:
            p = await self.auth.participant_by_token(conn, token)
        except HTTPException:
            return False
        return p.id == owner[0]

    async def participant(self, conn: HTTPConnection) -> tuple[ParticipantRow, StudyRow]:
        """The participant a request comes from, and their study.

        Raises:
            HTTPException: 401 without a token, 404 for an unknown one, 410 expired, 403 closed.
        """
        token = participant_token(conn)
        if not token:
            raise HTTPException(401, "open your personal invite link to take part")
        p = await self.auth.participant_by_token(conn, token)
        study = await _db(st.get_study, self.engine, p.study_id)
        if study.status != "open" and p.status != "completed":
            raise HTTPException(403, "this study is closed; thank you for your interest")
        self.last_seen[p.id] = time.time()
        return p, study

    def pacer(self, session_id: str | None) -> Pacer | None:
        """The pace and clock of a live study session (None when it is not live)."""
        if session_id is None or self._live(session_id) is None:
            return None
        return self._pacers.get(session_id)

    def _budget_reached(self, pacer: Pacer) -> None:
        """Store the moment a session's time budget ran out (called from its tick)."""
        if pacer.budget_at is None:
            return
        at, frame_id, i_episode, step = pacer.budget_at
        task = asyncio.get_running_loop().create_task(
            asyncio.to_thread(
                st.mark_budget, self.engine, pacer.live.id, at, frame_id, i_episode, step,
                pacer.running_s,
            )
        )  # fmt: skip
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    # ------------------------------------------------------------------ live sessions

    def _live(self, session_id: str | None) -> Any:
        return None if session_id is None else self.manager.get(session_id)

    def running_sessions(self, runs: list[StudyRunRow]) -> list[StudyRunRow]:
        """Runs whose session is live and not finished."""
        out = []
        for run in runs:
            live = self._live(run.session_id)
            if live is not None and not live.session.is_finished:
                out.append(run)
        return out

    async def close_sessions(self, session_ids: list[str]) -> None:
        """Stop live sessions and wait until the writer has put their rows on disk."""
        for sid in session_ids:
            if self._live(sid) is not None:
                await self.manager.close(sid)
            self._pacers.pop(sid, None)
        if self._tasks:
            await asyncio.gather(*self._tasks, return_exceptions=True)
        writer = getattr(self.app.state, "writer", None)
        if writer is not None:
            await asyncio.to_thread(writer.flush)

    async def flush(self) -> None:
        """Wait until queued log rows are written (before exports and curves)."""
        writer = getattr(self.app.state, "writer", None)
        if writer is not None:
            await asyncio.to_thread(writer.flush)

    # ------------------------------------------------------------------ participant flow

    def _teaching_def(self, d: st.StudyDefinition, step: st.Step) -> st.TeachingDef:
        if step.kind == "practice":
            assert d.practice is not None
            return d.practice
        assert step.condition is not None
        return d.condition(step.condition)

    def _step_runs(self, runs: list[StudyRunRow], i_step: int) -> list[StudyRunRow]:
        return [r for r in runs if r.i_step == i_step]

    def _teaching_state(
        self, d: st.StudyDefinition, tdef: st.TeachingDef, step_runs: list[StudyRunRow]
    ) -> dict[str, Any]:
        current = step_runs[-1] if step_runs else None
        live = self._live(current.session_id if current else None)
        pacer = self.pacer(current.session_id if current else None)
        n_done = len(live.session.costs) if live is not None else 0
        running_s = pacer.running_s if pacer is not None else 0.0
        if pacer is not None:
            is_complete, state = pacer.is_complete, pacer.state
        else:
            # Not live: complete only if a run of this step stopped at its budget.
            is_complete = any(r.budget_reached_at is not None for r in step_runs)
            state = "stopped" if is_complete else "ready"
        return {
            "session_id": current.session_id if current and live is not None else None,
            "teach_url": f"/study/teach/{current.session_id}" if current and live else None,
            "episodes": tdef.episodes,
            "minutes": tdef.minutes,
            "min_minutes": tdef.min_minutes,
            "episodes_done": n_done,
            "running_s": running_s,
            "budget_s": tdef.budget_s(),
            "min_s": tdef.min_s(),
            "left_s": max(0.0, tdef.min_s() - running_s),
            "state": state,
            "is_complete": bool(is_complete),
            "is_budget_reached": bool(pacer and pacer.budget_at) or any(
                r.budget_reached_at is not None for r in step_runs),
            "instructions": tdef.instructions,
            "task_instructions": d.task_instructions(tdef.task),
            "key_labels": d.task_key_labels(tdef.task),
            "task": tdef.task,
            "mode": tdef.mode,
            "view": tdef.view,
            "show_cost_curve": tdef.show_cost_curve,
            "allow_pause": tdef.allow_pause,
            "countdown": tdef.countdown,
        }  # fmt: skip

    async def state(self, p: ParticipantRow, study: StudyRow) -> dict[str, Any]:
        """What the participant page shows now."""
        d = st.definition_of(study)
        steps = st.flow(d, p.order)
        step = st.current_step(d, p)
        out: dict[str, Any] = {
            # Participants see the researcher's title, never the study's internal name.
            "study": {"title": d.title or "Study", "description": d.description},
            "participant": {"label": p.label, "status": p.status},
            "step": step.to_dict(),
            "i_step": p.i_step,
            "n_steps": len(steps),
            "n_conditions": len(p.order),
            "has_practice": d.practice is not None,
        }
        if step.kind == "consent":
            out["consent"] = d.consent
        elif step.kind in ("practice", "condition"):
            runs = await _db(st.runs_of, self.engine, p.id)
            out["teaching"] = self._teaching_state(
                d, self._teaching_def(d, step), self._step_runs(runs, p.i_step)
            )
            out["teaching"]["label"] = block_label(d, step, len(p.order))
            if step.kind == "practice":
                assert d.practice is not None
                out["teaching"]["is_skippable"] = d.practice.is_skippable
                out["teaching"]["calibration"] = await self._calibration_state(d, p)
        elif step.kind == "questionnaire":
            assert step.questionnaire is not None
            q = d.questionnaire(step.questionnaire)
            out["questionnaire"] = {
                "name": q.name,
                "kind": q.kind,
                "title": q.display_title(),
                "about": block_label(d, step, len(p.order)) if step.condition else None,
                "items": [i.model_dump() for i in q.resolved_items()],
            }
        else:
            out["thanks"] = d.thanks
            out["completion_code"] = d.completion_code_for(p)
            out["completion_url"] = d.completion_url_for(p)
        return out

    async def _calibration_state(
        self, d: st.StudyDefinition, p: ParticipantRow
    ) -> dict[str, Any] | None:
        """The practice's calibration for the page: trials, and whether it ran (None: none)."""
        cdef = d.practice.calibration if d.practice is not None else None
        if cdef is None:
            return None
        rows = await _db(cal.calibrations_of_participant, self.engine, p.id)
        finished = [r for r in rows if r.status != "pending"]
        return {
            "n_trials": cdef.trials,
            "is_required": cdef.is_required,
            "status": finished[-1].status if finished else "needed",
        }

    async def _credit(
        self, d: st.StudyDefinition, tdef: st.TeachingDef, p: ParticipantRow
    ) -> dict[str, Any]:
        """SessionConfig overrides from the participant's calibration, if the study applies it."""
        cdef = d.practice.calibration if d.practice is not None else None
        if cdef is None or not cdef.apply or st.CREDIT_PARAMS & set(tdef.params):
            return {}
        return calibrated(await _db(cal.latest_usable, self.engine, p.id))

    async def start(self, p: ParticipantRow, study: StudyRow) -> dict[str, Any]:
        """Start (or resume) the session of the participant's current teaching step.

        Raises:
            HTTPException: 409 if the step is not a teaching step, 503 if the server is full.
        """
        d = st.definition_of(study)
        step = st.current_step(d, p)
        if step.kind not in ("practice", "condition"):
            raise HTTPException(409, f"nothing to teach now (current step: {step.kind})")
        runs = self._step_runs(await _db(st.runs_of, self.engine, p.id), p.i_step)
        if runs and runs[-1].status == "running":
            if self._live(runs[-1].session_id) is not None:
                sid = runs[-1].session_id
                return {"session_id": sid, "teach_url": f"/study/teach/{sid}", "resumed": True}
            # The server restarted (or the idle janitor closed it): keep the run, start anew.
            await _db(st.end_run, self.engine, runs[-1].session_id, "interrupted")
        tdef = self._teaching_def(d, step)
        salt = PRACTICE_SALT if step.kind == "practice" else step.position + 1
        seed = participant_seed(study.seed, p.i_participant, salt)
        config = tdef.session_config(seed, sample_every=self.settings.sample_every)
        if step.kind == "condition":  # the practice itself runs the calibration
            config = replace(config, **await self._credit(d, tdef, p))
        try:
            live = await self.manager.create(config, show_panel=False)  # never for participants
        except RuntimeError as exc:
            raise HTTPException(503, f"the server is busy, please retry shortly ({exc})") from exc
        condition = "practice" if step.kind == "practice" else step.condition
        # The condition fixes speed, mode and episodes, and pausing unless it allows it; the
        # page hides them and the server refuses them. The session waits for Space.
        self._pacers[live.id] = Pacer(live, tdef, self._budget_reached)
        live.is_blinded = True  # the page's own messages do not name the agent or its phase
        self._owners[live.id] = (p.id, study.id)
        writer = getattr(self.app.state, "writer", None)
        if writer is not None:
            writer.update_session(
                live.id, study_id=study.id, condition=condition, participant_id=p.id
            )
        run = StudyRunRow(
            study_id=study.id,
            participant_id=p.id,
            session_id=live.id,
            condition=condition,
            i_step=p.i_step,
            position=step.position,
            is_practice=step.kind == "practice",
            seed=seed,
            started_at=time.time(),
            status="running",
        )
        await _db(st.add_run, self.engine, run)
        return {"session_id": live.id, "teach_url": f"/study/teach/{live.id}", "resumed": False}

    async def advance(self, p: ParticipantRow, study: StudyRow, skip: bool) -> None:
        """Finish the current teaching step (when complete, or skipping an optional practice).

        Raises:
            HTTPException: 409 when the step is not finished yet or is not a teaching step.
        """
        d = st.definition_of(study)
        step = st.current_step(d, p)
        if step.kind == "consent":
            raise HTTPException(409, "give consent first")
        if step.kind not in ("practice", "condition"):
            raise HTTPException(409, f"the current step is a {step.kind}, not teaching")
        tdef = self._teaching_def(d, step)
        runs = self._step_runs(await _db(st.runs_of, self.engine, p.id), p.i_step)
        state = self._teaching_state(d, tdef, runs)
        may_skip = skip and step.kind == "practice" and d.practice is not None
        if may_skip and not d.practice.is_skippable:  # type: ignore[union-attr]
            raise HTTPException(409, "this study's practice cannot be skipped")
        if not may_skip and step.kind == "practice":
            calibration = await self._calibration_state(d, p)
            if calibration and calibration["is_required"] and calibration["status"] == "needed":
                raise HTTPException(409, "do the reaction test first")
        if not may_skip and not state["is_complete"]:
            if tdef.episodes is not None and state["episodes_done"] < tdef.episodes:
                raise HTTPException(
                    409,
                    f"finish the {plural(tdef.episodes, 'episode')} first "
                    f"({state['episodes_done']} done so far)",
                )
            raise HTTPException(409, f"keep teaching for {state['left_s']:.0f} more seconds")
        for r in runs:
            pacer = self.pacer(r.session_id)
            running_s = pacer.running_s if pacer is not None else None
            await _db(st.end_run, self.engine, r.session_id, "done", running_s=running_s)
        await self.close_sessions([r.session_id for r in runs if self._live(r.session_id)])
        await _db(st.advance, self.engine, p.id, p.i_step)


def install_studies(app: FastAPI, settings: Settings) -> StudyService:
    """Add the study routers and pages to ``app`` and set ``app.state.session_guard``."""
    auth: AdminAuth = app.state.auth
    service = StudyService(app, settings, auth)
    app.state.admin_auth = auth
    app.state.studies = service
    app.state.session_guard = service.session_guard

    @app.exception_handler(_DefinitionHTTP)
    async def _definition_error(request: Request, exc: _DefinitionHTTP) -> JSONResponse:
        return JSONResponse({"detail": exc.detail, "errors": exc.errors}, status_code=422)

    app.include_router(_admin_router(service))
    app.include_router(_participant_router(service))
    app.include_router(_pages_router(service))
    return service


# --------------------------------------------------------------------------- routers


def _admin_router(service: StudyService) -> APIRouter:  # noqa: C901 - one closure per endpoint
    router = APIRouter(prefix="/api", tags=["studies"], responses=STUDY_ERRORS)

    def eng() -> Any:
        return service.engine

    async def study_of(request: Request, study_id: str) -> StudyRow:
        account = await service.auth.require(request)
        row = await _db(st.get_study, eng(), study_id)
        if not await service.auth.may_manage(account, row.id):
            raise HTTPException(404, f"no study {study_id!r}")  # theirs looks like unknown
        return row

    async def definition_from(request: Request) -> tuple[st.StudyDefinition, str]:
        raw = await _body(request)
        ctype = request.headers.get("content-type", "")
        try:
            text = raw.decode()
        except UnicodeDecodeError:
            raise HTTPException(422, "the study must be UTF-8 text") from None
        fmt = "yaml" if "yaml" in ctype else "json"
        return await _db(st.load_definition_text, text, source="", fmt=fmt), text

    @router.get("/studies")
    async def list_studies(request: Request) -> dict[str, Any]:
        account = await service.auth.require(request)
        rows = await _db(st.list_studies, eng())
        if not account.is_admin:
            assert account.user_id is not None
            mine = await asyncio.to_thread(users.owned, eng(), "study", account.user_id)
            rows = [(r, c) for r, c in rows if r.id in mine]
        return {"studies": [_study_public(r, c) for r, c in rows]}

    @router.post("/studies", status_code=201)
    async def create_study(request: Request) -> dict[str, Any]:
        account = await service.auth.require(request)
        definition, text = await definition_from(request)
        row = await _db(st.create_study, eng(), definition, source=text)
        await asyncio.to_thread(users.set_owner, eng(), "study", row.id, account)
        return _study_public(row, {})

    @router.post("/studies/validate")
    async def validate_study(request: Request) -> dict[str, Any]:
        """Check a definition as ``POST /studies`` would, storing nothing (422 as it would)."""
        await service.auth.require(request)
        definition, _ = await definition_from(request)
        return {"valid": True, "name": definition.name, "advisories": definition.advisories()}

    @router.get("/studies/{study_id}")
    async def get_study(request: Request, study_id: str) -> dict[str, Any]:
        row = await study_of(request, study_id)
        participants = await _db(st.list_participants, eng(), study_id)
        counts: dict[str, int] = {}
        for p in participants:
            counts[p.status] = counts.get(p.status, 0) + 1
        return _study_public(row, counts)

    @router.put("/studies/{study_id}")
    async def replace_study(request: Request, study_id: str) -> dict[str, Any]:
        await study_of(request, study_id)
        definition, text = await definition_from(request)
        return _study_public(await _db(st.update_study, eng(), study_id, definition, source=text))

    @router.patch("/studies/{study_id}")
    async def patch_study(request: Request, study_id: str) -> dict[str, Any]:
        await study_of(request, study_id)
        body = await _json_body(request, StudyPatch)
        return _study_public(await _db(st.update_study, eng(), study_id, status=body.status))

    @router.delete("/studies/{study_id}")
    async def delete_study(request: Request, study_id: str) -> dict[str, Any]:
        row = await study_of(request, study_id)
        runs = await _db(st.study_runs, eng(), study_id)
        running = service.running_sessions(runs)
        if running:
            labels = {p.id: p.label for p in await _db(st.list_participants, eng(), study_id)}
            who = ", ".join(f"{labels.get(r.participant_id, '?')} ({r.condition})" for r in running)
            raise HTTPException(
                409,
                f"study {row.name!r} has {len(running)} running session(s): {who}; wait until "
                "they finish, or delete those participants first",
            )
        await service.close_sessions([r.session_id for r in runs])
        counts = await _db(st.delete_study, eng(), study_id)
        return {"deleted": row.name, "rows_removed": counts}

    @router.get("/studies/{study_id}/participants")
    async def list_participants(request: Request, study_id: str) -> dict[str, Any]:
        row = await study_of(request, study_id)
        d = st.definition_of(row)
        ps = await _db(st.list_participants, eng(), study_id)
        return {"participants": [_participant_public(p, d) for p in ps]}

    @router.post("/studies/{study_id}/participants", status_code=201)
    async def add_participants(request: Request, study_id: str) -> dict[str, Any]:
        row = await study_of(request, study_id)
        body = await _json_body(request, ParticipantsCreate)
        new = await _db(st.add_participants, eng(), study_id, body.n, labels=body.labels)
        d = st.definition_of(row)
        base = public_base(request)
        return {
            "participants": [
                {**_participant_public(n.row, d), "token": n.token, "link": f"{base}/p/{n.token}"}
                for n in new
            ],
            "note": "links are shown once: only a hash of each token is stored",
        }

    @router.get("/studies/{study_id}/participants/{participant_id}")
    async def get_participant(request: Request, study_id: str, participant_id: str) -> Any:
        row = await study_of(request, study_id)
        p = await _db(st.get_participant, eng(), study_id, participant_id)
        runs = await _db(st.runs_of, eng(), participant_id)
        out = _participant_public(p, st.definition_of(row))
        out["runs"] = [
            {"session_id": r.session_id, "condition": r.condition, "position": r.position,
             "status": r.status, "seed": r.seed, "started_at": r.started_at,
             "ended_at": r.ended_at}
            for r in runs
        ]  # fmt: skip
        return out

    @router.delete("/studies/{study_id}/participants/{participant_id}")
    async def delete_participant(request: Request, study_id: str, participant_id: str) -> Any:
        await study_of(request, study_id)
        p = await _db(st.get_participant, eng(), study_id, participant_id)
        async with service._lock(p.id):
            await service.close_sessions(await _db(st.participant_session_ids, eng(), p.id))
            counts = await _db(st.delete_participant, eng(), p.id, kind="deleted")
        return {"deleted": p.label, "rows_removed": counts}

    @router.post("/studies/{study_id}/participants/{participant_id}/link")
    async def reissue_link(request: Request, study_id: str, participant_id: str) -> Any:
        await study_of(request, study_id)
        token = await _db(st.reissue_token, eng(), study_id, participant_id)
        base = public_base(request)
        return {"token": token, "link": f"{base}/p/{token}"}

    @router.get("/studies/{study_id}/export", response_class=StreamingResponse, responses=ZIP)
    async def export_study(request: Request, study_id: str) -> StreamingResponse:
        row = await study_of(request, study_id)
        folder = f"{exports.safe_name(row.name)}-{time.strftime('%Y%m%d-%H%M%S', time.gmtime())}"
        respond = _zip_response(
            lambda f: exports.export_study(eng(), study_id, f, folder=folder),
            f"{folder}.zip",
            prelude=service.flush,
        )
        return await respond()

    @router.get(
        "/studies/{study_id}/sessions/{session_id}/export",
        response_class=StreamingResponse,
        responses=ZIP,
    )
    async def export_study_session(request: Request, study_id: str, session_id: str) -> Any:
        await study_of(request, study_id)
        run = await _db(st.run_for_session, eng(), session_id)
        if run is None or run.study_id != study_id:
            raise HTTPException(404, "no such session in this study")
        return await _session_zip(service, session_id)

    @router.get("/sessions/{session_id}/export", response_class=StreamingResponse, responses=ZIP)
    async def export_session(request: Request, session_id: str) -> Any:
        # Researchers only: the export names the condition a blinded participant ran.
        if not await service.session_guard(request, session_id, participants=False):
            raise HTTPException(404, "no such session")
        return await _session_zip(service, session_id)

    @router.get("/studies/{study_id}/dashboard")
    async def dashboard(request: Request, study_id: str) -> dict[str, Any]:
        row = await study_of(request, study_id)
        return await _dashboard(service, row)

    @router.get("/studies/{study_id}/curves")
    async def curves(request: Request, study_id: str) -> dict[str, Any]:
        await study_of(request, study_id)
        await service.flush()
        raw = await _db(st.episode_costs, eng(), study_id)
        return {"per_participant": raw, "aggregate": st.aggregate_curves(raw)}

    @router.get(
        "/studies/{study_id}/curves.png",
        response_class=Response,
        responses={200: {"description": "The plot.", "content": {"image/png": {}}}},
    )
    async def curves_png(request: Request, study_id: str) -> Response:
        row = await study_of(request, study_id)
        await service.flush()
        raw = await _db(st.episode_costs, eng(), study_id)
        png = await asyncio.to_thread(_plot_curves, row.name, raw)
        return Response(png, media_type="image/png", headers={"Cache-Control": "no-store"})

    return router


async def _session_zip(service: StudyService, session_id: str) -> StreamingResponse:
    await service.flush()

    def write(f: Any) -> None:
        try:
            exports.export_session(service.engine, session_id, f)
        except KeyError:
            raise HTTPException(404, "no such session") from None

    respond = _zip_response(write, f"session-{session_id}.zip", prelude=_noop)
    return await respond()


async def _noop() -> None:
    return None


async def _dashboard(service: StudyService, row: StudyRow) -> dict[str, Any]:
    d = st.definition_of(row)
    participants = await _db(st.list_participants, service.engine, row.id)
    runs = await _db(st.study_runs, service.engine, row.id)
    stored = await _db(
        st.costs_by_session,
        service.engine,
        [r.session_id for r in runs if service._live(r.session_id) is None],
    )
    calibration: dict[str, dict[str, Any]] = {}
    for c in await _db(cal.calibrations_of_study, service.engine, row.id):
        if c.participant_id is not None and c.status != "pending":  # oldest first: latest wins
            calibration[c.participant_id] = {
                "status": c.status, "median_s": c.median_s, "spread_s": c.spread_s,
                "n_used": c.n_used, "n_trials": len(c.foreperiods_ms),
            }  # fmt: skip
    now = time.time()
    by_participant: dict[str, list[StudyRunRow]] = {}
    for r in runs:
        by_participant.setdefault(r.participant_id, []).append(r)
    out = []
    for p in participants:
        curves: dict[str, list[float]] = {}
        live_info = None
        for r in by_participant.get(p.id, []):
            live = service._live(r.session_id)
            costs = list(live.session.costs) if live is not None else stored.get(r.session_id, [])
            curves.setdefault(r.condition, []).extend(costs)
            if live is not None and r.i_step == p.i_step:
                s = live.session
                pacer = service.pacer(r.session_id)
                tdef = d.practice if r.is_practice else d.condition(r.condition)
                live_info = {
                    "session_id": r.session_id,
                    "condition": r.condition,
                    "episode": s.i_episode,
                    "step": s.step,
                    "n_presses": pacer.n_presses if pacer is not None else None,
                    "running_s": pacer.running_s if pacer is not None else None,
                    "budget_s": tdef.budget_s() if tdef is not None else None,
                    "min_s": tdef.min_s() if tdef is not None else None,
                    "pace": pacer.state if pacer is not None else None,
                    "n_feedback": live.n_feedback,
                    "n_connections": len(live.connections),
                    "is_paused": s.is_paused,
                    "is_finished": s.is_finished,
                    "mode": s.mode,
                    "phase": s.phase,
                }
        seen = service.last_seen.get(p.id)
        is_online = bool(live_info and live_info["n_connections"]) or (
            seen is not None and now - seen < ONLINE_WINDOW
        )
        out.append(
            {
                **_participant_public(p, d),
                "last_seen": seen,
                "time_in_step_s": now - p.step_started_at if p.step_started_at else None,
                "is_online": is_online,
                "live": live_info,
                "curves": curves,
                "calibration": calibration.get(p.id),
            }
        )
    return {
        "study": {"id": row.id, "name": row.name, "status": row.status},
        "conditions": [c.name for c in d.conditions],
        "participants": out,
        "n_online": sum(1 for p in out if p["is_online"]),
        "server_time": time.time(),
    }


def _plot_curves(title: str, raw: dict[str, dict[str, list[float]]]) -> bytes:
    """Mean ± std of the cost per episode for each condition, as a PNG."""
    import matplotlib  # noqa: PLC0415 - heavy, only for this endpoint

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    agg = st.aggregate_curves(raw)
    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    try:
        for condition, c in agg.items():
            if not c["episode"]:
                continue
            mean = [float(v) for v in c["mean"]]
            std = [float(v) for v in c["std"]]
            n_max = int(max(c["n"]))
            ax.plot(c["episode"], mean, marker="o", ms=3, label=f"{condition} (n={n_max})")
            ax.fill_between(
                c["episode"],
                [m - s for m, s in zip(mean, std, strict=True)],
                [m + s for m, s in zip(mean, std, strict=True)],
                alpha=0.2,
            )
        if not agg:
            ax.text(0.5, 0.5, "no episodes yet", ha="center", va="center", transform=ax.transAxes)
        ax.set_xlabel("episode")
        ax.set_ylabel("cost (lower is better)")
        ax.set_title(f"{title}: cost per episode, mean ± std across participants")
        if agg:
            ax.legend()
        ax.grid(alpha=0.3)
        buf = io.BytesIO()
        fig.tight_layout()
        fig.savefig(buf, format="png")
        return buf.getvalue()
    finally:
        plt.close(fig)


def _participant_router(service: StudyService) -> APIRouter:  # noqa: C901 - closures
    router = APIRouter(
        prefix="/api/participant", tags=["participant"], responses=PARTICIPANT_ERRORS
    )

    @router.get("")
    async def state(request: Request) -> dict[str, Any]:
        p, study = await service.participant(request)
        return await service.state(p, study)

    @router.post("/consent")
    async def consent(request: Request) -> dict[str, Any]:
        p, study = await service.participant(request)
        body = await _json_body(request, Consent, 4096)
        async with service._lock(p.id):
            p, study = await service.participant(request)
            step = st.current_step(st.definition_of(study), p)
            if step.kind != "consent":
                raise HTTPException(409, "consent was already given")
            if not body.agree:
                raise HTTPException(
                    422, "agree: consent is required to take part (you may close this page)"
                )
            p = await _db(st.advance, service.engine, p.id, p.i_step)
        return await service.state(p, study)

    @router.post("/start")
    async def start(request: Request) -> dict[str, Any]:
        async with service._lock((await service.participant(request))[0].id):
            p, study = await service.participant(request)
            return await service.start(p, study)

    @router.post("/advance")
    async def advance(request: Request) -> dict[str, Any]:
        body = await _json_body(request, Advance, 4096)
        async with service._lock((await service.participant(request))[0].id):
            p, study = await service.participant(request)
            await service.advance(p, study, body.skip)
            p, study = await service.participant(request)
        return await service.state(p, study)

    @router.post(
        "/calibration",
        status_code=201,
        responses={409: {"model": ErrorOut, "description": "No reaction test in this step."}},
    )
    async def start_calibration(request: Request) -> CalibrationPublic:
        """Start the practice's reaction test (the study fixes its trials)."""
        async with service._lock((await service.participant(request))[0].id):
            p, study = await service.participant(request)
            d = st.definition_of(study)
            step = st.current_step(d, p)
            cdef = d.practice.calibration if d.practice is not None else None
            if step.kind != "practice" or cdef is None:
                raise HTTPException(409, f"no reaction test now (current step: {step.kind})")
            runs = service._step_runs(await _db(st.runs_of, service.engine, p.id), p.i_step)
            if not runs or runs[-1].status != "running" or not service._live(runs[-1].session_id):
                raise HTTPException(409, "start the practice first")
            return await calibration.start(
                service.engine, runs[-1].session_id, cdef.trials, study_id=study.id,
                participant_id=p.id,
            )  # fmt: skip

    @router.put("/calibration", responses=calibration.ERRORS)
    async def upload_calibration(request: Request) -> CalibrationPublic:
        """Upload the reaction test's trials; answers the estimate."""
        p, _ = await service.participant(request)
        body = await _json_body(request, calibration.CalibrationUpload)
        return await calibration.upload(service.engine, body, participant_id=p.id)

    @router.post("/questionnaire")
    async def questionnaire(request: Request) -> dict[str, Any]:
        raw = await _body(request, MAX_ANSWERS_BODY)
        try:
            data = json.loads(raw or b"{}")
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise HTTPException(422, "body must be JSON") from None
        if not isinstance(data, dict) or set(data) - {"questionnaire", "answers"}:
            raise HTTPException(422, "body must be {questionnaire, answers}")
        async with service._lock((await service.participant(request))[0].id):
            p, study = await service.participant(request)
            d = st.definition_of(study)
            step = st.current_step(d, p)
            if step.kind != "questionnaire" or step.questionnaire != data.get("questionnaire"):
                raise HTTPException(409, f"no such questionnaire now (current step: {step.kind})")
            assert step.questionnaire is not None
            q = d.questionnaire(step.questionnaire)
            try:
                answers = st.validate_answers(q, data.get("answers"))
            except st.InvalidInput as exc:
                raise HTTPException(422, str(exc)) from None
            await _db(st.submit_questionnaire, service.engine, p, step, q, answers)
            p = await _db(st.advance, service.engine, p.id, p.i_step)
        return await service.state(p, study)

    @router.post("/withdraw")
    async def withdraw(request: Request) -> JSONResponse:
        token = participant_token(request)
        if not token:
            raise HTTPException(401, "open your personal invite link to withdraw")
        try:  # who first, then what (the access matrix: authentication before validation)
            p = await service.auth.participant_by_token(request, token)
        except HTTPException as exc:
            if exc.status_code != 410:
                raise
            # An expired link may still withdraw: look it up ignoring the expiry.
            p = await service.auth.participant_by_token(request, token, now=0.0)
        body = await _json_body(request, Withdraw, 4096)
        if not body.confirm:
            raise HTTPException(422, "confirm: set to true to withdraw and delete your data")
        async with service._lock(p.id):
            sessions = await _db(st.participant_session_ids, service.engine, p.id)
            await service.close_sessions(sessions)
            counts = await _db(st.delete_participant, service.engine, p.id, kind="withdrawn")
        service.last_seen.pop(p.id, None)
        response = JSONResponse(
            {"withdrawn": True, "rows_removed": counts,
             "message": "You have withdrawn. Everything recorded about you has been deleted."}
        )  # fmt: skip
        response.delete_cookie(PARTICIPANT_COOKIE)
        return response

    return router


#: Recruitment-platform ids accepted on the open link (Prolific's are 24 hex digits).
EXTERNAL_ID_PATTERN = r"[A-Za-z0-9_.\-]{1,128}"


def _set_participant_cookie(request: Request, response: Response, token: str) -> None:
    response.set_cookie(
        PARTICIPANT_COOKIE,
        token,
        httponly=True,
        samesite="lax",
        secure=request.app.state.settings.is_production or request.url.scheme == "https",
        max_age=90 * 86400,
    )


def _message_page(
    title: str, text: str, status: int, headers: dict[str, str] | None = None
) -> HTMLResponse:
    """A participant-facing page with one message (invalid link, closed study, ...)."""
    page = (WEB_DIR / "study_message.html").read_text()
    page = page.replace("{title}", html.escape(title)).replace("{text}", html.escape(text))
    return HTMLResponse(page, status_code=status, headers=headers)


def _pages_router(service: StudyService) -> APIRouter:  # noqa: C901 - closures
    router = APIRouter(include_in_schema=False)

    async def admin_page(request: Request, name: str) -> Response:
        if await service.auth.maybe_account(request) is None:
            target = request.url.path
            root = request.scope.get("root_path", "")
            return RedirectResponse(f"{root}/admin/login?next={target}", status_code=303)
        return FileResponse(WEB_DIR / name)

    @router.get("/admin/login", response_class=HTMLResponse)
    async def login_page() -> FileResponse:
        return FileResponse(WEB_DIR / "study_login.html")

    @router.get("/admin", response_class=HTMLResponse)
    async def admin_home(request: Request) -> Response:
        return await admin_page(request, "study_admin.html")

    @router.get("/admin/studies/{study_id}", response_class=HTMLResponse)
    async def admin_study(request: Request, study_id: str) -> Response:
        return await admin_page(request, "study_detail.html")

    @router.get("/p/{token}", response_class=HTMLResponse)
    async def invite(request: Request, token: str) -> Response:
        response = FileResponse(WEB_DIR / "study_participant.html")
        if is_token_shaped(token):  # anything else cannot be a token (nor a latin-1 cookie)
            _set_participant_cookie(request, response, token)
        response.headers["Referrer-Policy"] = "no-referrer"
        return response

    @router.get("/s/{study_id}", response_class=HTMLResponse)
    async def open_link(request: Request, study_id: str) -> Response:
        """The open study link of a recruitment platform: a participant is made on arrival."""
        try:
            study = await _db(st.get_study, service.engine, study_id)
        except HTTPException:
            return _message_page("This link is not valid", "Please check the link.", 404)
        d = st.definition_of(study)
        r = d.recruitment
        if r is None or not r.is_open or study.status != "open":
            return _message_page("This study is closed", "Thank you for your interest.", 403)
        params = request.query_params
        ids = {
            "external_id": params.get(r.participant_param),
            "external_study_id": params.get(r.study_param),
            "external_session_id": params.get(r.session_param),
        }
        for name, value in ids.items():
            if value is not None and not re.fullmatch(EXTERNAL_ID_PATTERN, value):
                what = name.replace("_", " ")
                return _message_page("This link is not valid", f"Bad {what}.", 422)
        if not ids["external_id"]:
            return _message_page(
                "This link is missing your participant id",
                f"Please open the study from the recruitment platform (the link needs "
                f"{r.participant_param}).",
                422,
            )
        # The same browser coming back (a reload, a second click): resume.
        token = participant_token(request)
        if token:
            try:
                p = await _db(st.participant_by_token, service.engine, token)
                if p.study_id == study.id and p.external_id == ids["external_id"]:
                    root = request.scope.get("root_path", "")
                    return RedirectResponse(f"{root}/study", status_code=303)
            except HTTPException:
                pass
        # New participants per client address and minute: anyone holding the public link could
        # otherwise fill the study's places (max_participants) or its database from one machine.
        if not service.open_link_limiter.hit(service.open_link_item, study.id, client_key(request)):
            return _message_page(
                "Please wait a minute",
                "Many people joined from your network just now; open the link again in a minute.",
                429,
                headers={"Retry-After": "60"},
            )
        try:
            new = await _db(st.add_participants, service.engine, study.id, 1, external=ids)
        except HTTPException as exc:
            if exc.status_code == 409 and exc.detail == st.STUDY_FULL:
                return _message_page("This study is full", str(exc.detail), 409)
            if exc.status_code == 409:
                return _message_page("You have already taken part", str(exc.detail), 409)
            raise
        response = RedirectResponse(f"{request.scope.get('root_path', '')}/study", status_code=303)
        _set_participant_cookie(request, response, new[0].token)
        response.headers["Referrer-Policy"] = "no-referrer"
        return response

    @router.get("/study", response_class=HTMLResponse)
    async def flow_page() -> FileResponse:
        return FileResponse(WEB_DIR / "study_participant.html")

    @router.get("/favicon.ico")
    async def favicon() -> FileResponse:
        return FileResponse(WEB_DIR / "static" / "favicon.svg", media_type="image/svg+xml")

    @router.get("/study/teach/{session_id}", response_class=HTMLResponse)
    async def study_teach(request: Request, session_id: str) -> HTMLResponse:
        page = (WEB_DIR / "teach.html").read_text()
        # The block's settings go on <body> as data attributes (no inline script: the CSP);
        # only for the participant who runs the session (or the researcher).
        attrs: dict[str, str] = {"study": "1"}
        run = await _db(st.run_for_session, service.engine, session_id)
        if run is not None and await service.session_guard(request, session_id):
            study = await _db(st.get_study, service.engine, run.study_id)
            d = st.definition_of(study)
            tdef = d.practice if run.is_practice else d.condition(run.condition)
            if tdef is not None:
                attrs |= {
                    "view": tdef.view,
                    "curve": "1" if tdef.show_cost_curve else "0",
                    "pause": "1" if tdef.allow_pause else "0",
                    "countdown": str(tdef.countdown),
                    "keys": json.dumps(d.task_key_labels(tdef.task)),
                }
        data = " ".join(f'data-{k}="{html.escape(v)}"' for k, v in attrs.items())
        page = page.replace('<body class="teach"', f'<body class="teach study-teach" {data}')
        page = page.replace("<title>coachlab — teach</title>", "<title>Study</title>")
        inject = (
            '<link rel="stylesheet" href="/static/study.css">\n'
            '<script src="/static/study_teach.js"></script>\n'
        )
        return HTMLResponse(page.replace("</body>", inject + "</body>"))

    return router
