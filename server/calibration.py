"""REST for reaction-delay calibrations, run from a session's teach page (study or free).

``POST /api/sessions/{id}/calibration`` hands out a random trial schedule; the page runs the
trials on its own clock (``web/static/calibrate.js``) and ``PUT``s the raw stamps back; the
server computes each delay and the estimate (:mod:`coachlab.learners.delay`) and stores all of
it (:mod:`coachlab.storage.calibrations`). A study participant's latest usable estimate sets the
credit of their later sessions (``server/studies.py``); a free session passes its
``calibration_id`` to ``POST /api/sessions``.

What a delay includes: from the animation frame in which the page first drew the stimulus
(``requestAnimationFrame``'s timestamp) to the key event's ``timeStamp``, both on the page's
``performance.now()`` clock. So it includes the person's reaction, the compositor and display
latency after that frame was produced (one to three refreshes, ~17-50 ms at 60 Hz, plus the
monitor's own lag) and the keyboard's and the OS's input latency; it does not include any
network time. In teaching, a correction is credited back from the step at which the key reached
the server, so the credited delay there also contains the state's way to the screen and the key's
way to the server (the page's round trip, shown as its latency) - the default 0.2-0.6 s window
ignores that too.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from typing import Annotated, Any, TypeVar

from fastapi import APIRouter, Depends, HTTPException, Request
from pydantic import BaseModel, ConfigDict, Field, model_validator

from coachlab.learners.delay import credit_for_delay
from coachlab.server.auth import AUTH_ERRORS, ErrorOut, session_access
from coachlab.server.openapi import JsonFloat, JsonInt
from coachlab.server.protocol import MAX_CLIENT_INT, MAX_CLIENT_TIME
from coachlab.storage import calibrations as cal
from coachlab.storage import studies as st
from coachlab.storage.models import DelayCalibrationRow

T = TypeVar("T")
#: Most calibrations one session may start (each stores a row).
MAX_PER_SESSION = 10

ClientMs = Annotated[JsonFloat, Field(ge=-MAX_CLIENT_TIME, le=MAX_CLIENT_TIME)]
Frame = Annotated[JsonInt, Field(ge=0, le=MAX_CLIENT_INT)]


class CalibrationStart(BaseModel):
    """Body of ``POST /api/sessions/{id}/calibration``."""

    model_config = ConfigDict(extra="forbid")

    n_trials: Annotated[JsonInt, Field(ge=cal.MIN_TRIALS, le=cal.MAX_TRIALS)] | None = Field(
        default=None,
        description=f"Trials (free sessions; default {cal.DEFAULT_TRIALS}). A study fixes it.",
    )


class TrialIn(BaseModel):
    """One trial as the page measured it (``performance.now()`` milliseconds)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    i_trial: Annotated[JsonInt, Field(ge=0, le=cal.MAX_TRIALS)]
    start_time: ClientMs = Field(description="The trial's foreperiod began [ms].")
    shown_time: ClientMs | None = Field(
        description="Timestamp of the animation frame that first drew the stimulus [ms]; null "
        "when Space came before it."
    )
    press_time: ClientMs | None = Field(
        description="KeyboardEvent.timeStamp of the trial's first Space [ms]; null: no press "
        f"within {cal.RESPONSE_WINDOW_MS:.0f} ms of the stimulus."
    )
    shown_frame: Frame | None = Field(description="Frames the page had drawn at the stimulus.")
    press_frame: Frame | None = Field(description="Frames the page had drawn at the press.")

    @model_validator(mode="after")
    def _ordered(self) -> TrialIn:
        for name in ("shown_time", "press_time"):
            t = getattr(self, name)
            if t is not None and t < self.start_time:
                raise ValueError(f"{name} precedes start_time")
        return self


class CalibrationUpload(BaseModel):
    """Body of ``PUT /api/sessions/{id}/calibration``: the trials of a started calibration."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    calibration_id: str = Field(max_length=32)
    trials: list[TrialIn] = Field(max_length=cal.MAX_TRIALS)
    frame_ms: Annotated[JsonFloat, Field(gt=0, le=1000)] | None = Field(
        default=None, description="Median interval between the page's animation frames [ms]."
    )


class CalibrationPublic(BaseModel):
    """A calibration: its schedule and, once the trials are in, the estimate."""

    calibration_id: str
    session_id: str
    status: str = Field(description="pending, done (usable) or failed (< 5 usable trials).")
    n_trials: int
    foreperiods_ms: list[float] = Field(
        description="Per trial, the wait from its start to the stimulus [ms]."
    )
    response_window_ms: float = Field(description="How long the page waits for a press [ms].")
    median_s: float | None = Field(description="Median reaction delay [s].")
    spread_s: float | None = Field(description="Scaled MAD (robust sd) of the delay [s].")
    n_used: int | None
    n_anticipations: int | None
    n_misses: int | None
    n_outliers: int | None
    method: str
    credit_weights: list[float] | None = Field(
        description="Credit c_k over the past steps k = 0, 1, ... (50 Hz) that the estimate "
        "gives a session (null unless done)."
    )


def public(row: DelayCalibrationRow) -> CalibrationPublic:
    """The API view of a calibration row."""
    weights = None
    if row.status == "done" and row.median_s is not None and row.spread_s is not None:
        weights = list(credit_for_delay(row.median_s, row.spread_s).weights)
    return CalibrationPublic(
        calibration_id=row.id,
        session_id=row.session_id,
        status=row.status,
        n_trials=len(row.foreperiods_ms),
        foreperiods_ms=list(row.foreperiods_ms),
        response_window_ms=cal.RESPONSE_WINDOW_MS,
        median_s=row.median_s,
        spread_s=row.spread_s,
        n_used=row.n_used,
        n_anticipations=row.n_anticipations,
        n_misses=row.n_misses,
        n_outliers=row.n_outliers,
        method=row.method,
        credit_weights=weights,
    )


async def _db(fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
    return await asyncio.to_thread(fn, *args, **kwargs)


async def start(
    engine: Any,
    session_id: str,
    n_trials: int,
    *,
    study_id: str | None = None,
    participant_id: str | None = None,
) -> CalibrationPublic:
    """Store a new pending calibration of a live session and return its schedule.

    Raises:
        HTTPException: 409 after :data:`MAX_PER_SESSION` calibrations of the session.
    """
    if await _db(cal.count_for_session, engine, session_id) >= MAX_PER_SESSION:
        raise HTTPException(409, f"at most {MAX_PER_SESSION} calibrations per session")
    row = await _db(
        cal.create_calibration,
        engine,
        session_id,
        n_trials,
        study_id=study_id,
        participant_id=participant_id,
    )
    return public(row)


async def upload(
    engine: Any,
    body: CalibrationUpload,
    *,
    session_id: str | None = None,
    participant_id: str | None = None,
) -> CalibrationPublic:
    """Check a calibration's trials against its schedule, estimate, store; the result.

    Args:
        engine: The database.
        body: The upload.
        session_id: The calibration must belong to this session (free sessions) ...
        participant_id: ... or to this participant (studies).

    Raises:
        HTTPException: 404 for a calibration not of this session / participant, 409 if it
            was already uploaded, 422 if the trials do not match the schedule.
    """
    row = await _db(cal.get_calibration, engine, body.calibration_id)
    is_theirs = row is not None and (
        (session_id is not None and row.session_id == session_id and row.participant_id is None)
        or (participant_id is not None and row.participant_id == participant_id)
    )
    if row is None or not is_theirs:
        raise HTTPException(404, f"no calibration {body.calibration_id!r} here")
    if row.status != "pending":
        raise HTTPException(409, "this calibration is already complete; start a new one")
    for t in body.trials:
        fp = row.foreperiods_ms[t.i_trial] if t.i_trial < len(row.foreperiods_ms) else 0.0
        # A stimulus drawn before its foreperiod ended was not drawn by our page.
        if t.shown_time is not None and t.shown_time - t.start_time < fp - 1.0:
            raise HTTPException(422, f"trials[{t.i_trial}]: shown before its foreperiod")
    stamps = [cal.TrialStamps(**t.model_dump()) for t in body.trials]
    try:
        done = await _db(cal.complete_calibration, engine, row.id, stamps, body.frame_ms)
    except ValueError as exc:
        raise HTTPException(422, str(exc)) from exc
    return public(done)


#: Error responses of the calibration endpoints.
ERRORS: dict[int | str, dict[str, Any]] = {
    **AUTH_ERRORS,
    404: {"model": ErrorOut, "description": "No such session (or calibration) for this caller."},
    409: {"model": ErrorOut, "description": "Not now (a study session: its participant uses "
          "/api/participant/calibration), too many calibrations, or already complete."},
}  # fmt: skip


def build_router() -> APIRouter:
    """The free sessions' calibration endpoints (a study's are ``/api/participant/...``)."""
    router = APIRouter(tags=["calibration"])

    @router.post(
        "/api/sessions/{session_id}/calibration",
        status_code=201,
        dependencies=[Depends(session_access)],
        responses=ERRORS,
    )
    async def start_calibration(
        session_id: str, body: CalibrationStart, request: Request
    ) -> CalibrationPublic:
        """Start a reaction-delay calibration: a random schedule of foreperiods."""
        engine = request.app.state.engine
        if request.app.state.manager.get(session_id) is None:
            raise HTTPException(409, "the session is not live")
        if await _db(st.run_for_session, engine, session_id) is not None:
            raise HTTPException(409, "a study's participant uses /api/participant/calibration")
        return await start(engine, session_id, body.n_trials or cal.DEFAULT_TRIALS)

    @router.put(
        "/api/sessions/{session_id}/calibration",
        dependencies=[Depends(session_access)],
        responses=ERRORS,
    )
    async def upload_calibration(
        session_id: str, body: CalibrationUpload, request: Request
    ) -> CalibrationPublic:
        """Upload a calibration's trials; answers the estimate (stored with the stamps)."""
        return await upload(request.app.state.engine, body, session_id=session_id)

    return router


def calibrated(row: DelayCalibrationRow | None) -> dict[str, Any]:
    """SessionConfig overrides a usable calibration gives ({} for None or an unusable one)."""
    if row is None or row.status != "done" or row.median_s is None or row.spread_s is None:
        return {}
    if not (math.isfinite(row.median_s) and math.isfinite(row.spread_s)):
        return {}
    return {"delay_median": row.median_s, "delay_spread": row.spread_s, "calibration_id": row.id}
