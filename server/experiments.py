"""Headless experiments over HTTP: the ``/api/experiments`` routes (and simulated teachers).

An experiment is submitted with ``POST /api/experiments`` (the body takes the options of
``coachlab experiment``, see :mod:`coachlab.server.experiment_models`) and queued by the
:class:`~coachlab.server.experiment_queue.ExperimentService`, which runs it with the same runner
as the CLI; ``DELETE`` stops it within a fraction of a second; the results are the CLI's
outputs for the same spec, byte for byte.

The router also lets a simulated teacher (``coachlab teacher``) mark the live session it drives
(``POST /api/sessions/{id}/simulated-teacher``), so the session log says it was not a person.
"""

from __future__ import annotations

import asyncio
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, HTTPException, Query, Request
from fastapi.responses import PlainTextResponse, Response

from coachlab.server.auth import auth_of, researcher, session_access
from coachlab.server.experiment_models import (
    ERRORS,
    NOT_DONE,
    NOT_FOUND,
    CurvesPublic,
    ErrorOut,
    ExperimentCreate,
    ExperimentPublic,
    PlotList,
    Progress,
    SimulatedTeacherIn,
    SimulatedTeacherPublic,
    SummaryPublic,
)
from coachlab.server.experiment_queue import ExperimentService
from coachlab.storage import users
from coachlab.storage.experiments import ACTIVE, ExperimentRow
from coachlab.storage.writer import BatchWriter
from coachlab.teaching.experiments.blocks import total_rollouts

__all__ = ["ExperimentService", "build_router", "router"]


def public(
    service: ExperimentService, row: ExperimentRow, plots: list[str] | None = None
) -> ExperimentPublic:
    """The API view of an experiment."""
    done, elapsed, eta = service.progress(row)
    base = f"/api/experiments/{row.id}"
    return ExperimentPublic(
        id=row.id,
        status=row.status,  # type: ignore[arg-type]
        created_at=row.created_at,
        started_at=row.started_at,
        finished_at=row.finished_at,
        spec=row.spec,
        executor=row.executor,
        progress=Progress(
            done=done,
            total=row.total,
            fraction=done / row.total if row.total else 1.0,
            elapsed_s=elapsed,
            eta_s=eta,
        ),
        error=row.error,
        n_resumes=row.n_resumes,
        wall_time_s=row.wall_time,
        plots=plots or [],
        links={
            "self": base,
            "curves": f"{base}/curves",
            "curves_csv": f"{base}/curves?format=csv",
            "summary": f"{base}/summary",
            "plots": f"{base}/plots",
        },
    )


# ---------------------------------------------------------------------- the router


def _service(request: Request) -> ExperimentService:
    service: ExperimentService = request.app.state.experiments
    return service


#: The caller's account (the router's ``researcher`` dependency, solved once per request).
Caller = Annotated[users.Account, Depends(researcher)]


async def _row(request: Request, experiment_id: str, account: users.Account) -> ExperimentRow:
    """The experiment's row, if ``account`` may see it (researchers: their own; 404 otherwise)."""
    row = await asyncio.to_thread(_service(request).store.get, experiment_id)
    if row is None or not await auth_of(request).may_manage(account, experiment_id, "experiment"):
        raise HTTPException(404, f"no experiment {experiment_id!r}")
    return row


def _not_done(row: ExperimentRow) -> HTTPException:
    return HTTPException(
        409,
        f"experiment {row.id} is {row.status}; results are available once it is done",
    )


async def _done(
    request: Request, experiment_id: str, account: users.Account
) -> tuple[ExperimentService, ExperimentRow]:
    """The service and a finished experiment's row (404 unknown, 409 not done)."""
    service = _service(request)
    row = await _row(request, experiment_id, account)
    if row.status != "done":
        raise _not_done(row)
    return service, row


router = APIRouter(
    prefix="/api/experiments",
    tags=["experiments"],
    dependencies=[Depends(researcher)],
    responses=ERRORS,
)
"""The ``/api/experiments`` routes, for the admin token only (state comes from ``app.state``)."""
teacher_router = APIRouter(tags=["sessions"])
"""The simulated-teacher routes of live sessions (the session id is the capability)."""


@router.post(
    "",
    status_code=201,
    responses={429: {"model": ErrorOut, "description": "The experiment queue is full."}},
    summary="Queue an experiment",
)
async def create_experiment(
    body: ExperimentCreate, request: Request, account: Caller
) -> ExperimentPublic:
    """Queue agents x etas x seeded runs; poll ``GET /api/experiments/{id}`` for progress.

    A spec pydantic cannot reject alone, or a budget (runs x rollouts over every agent and
    eta) above ``COACHLAB_MAX_EXPERIMENT_ROLLOUTS``, gets a 422 naming the field.
    """
    service = _service(request)
    try:
        spec = body.to_spec()
        placement = body.to_placement()
    except ValueError as exc:
        raise _invalid(("body",), str(exc)) from exc
    budget = total_rollouts(spec)
    cap = service.settings.max_experiment_rollouts
    if budget > cap:
        raise _invalid(
            ("body", "rollouts"),
            f"budget of {budget} rollouts (runs x rollouts over every agent and eta) exceeds "
            f"the cap of {cap} rollouts (COACHLAB_MAX_EXPERIMENT_ROLLOUTS)",
        )
    if placement.executor == "ray":
        from coachlab.teaching.experiments.ray_executor import ray_available

        if not ray_available():
            raise _invalid(
                ("body", "executor"),
                "Ray is not installed on the server: pip install 'coachlab[ray]'",
            )
    try:
        experiment_id = await asyncio.to_thread(
            service.submit, spec, placement.executor, placement.address
        )
    except OverflowError as exc:
        raise HTTPException(429, str(exc)) from exc
    await asyncio.to_thread(users.set_owner, service.store.engine, "experiment", experiment_id,
                            account)  # fmt: skip
    return public(service, await _row(request, experiment_id, account))


@router.get(
    "",
    summary="List experiments",
)
async def list_experiments(
    request: Request, account: Caller, limit: Annotated[int, Query(ge=1, le=1000)] = 100
) -> list[ExperimentPublic]:
    """The newest experiments first (a researcher's own; an admin's: everyone's)."""
    service = _service(request)
    owner = None if account.is_admin else account.user_id
    rows = await asyncio.to_thread(service.store.recent, limit, owner)
    return [public(service, r) for r in rows]


@router.get(
    "/{experiment_id}",
    responses=NOT_FOUND,
    summary="Status, progress and ETA",
)
async def get_experiment(experiment_id: str, request: Request, account: Caller) -> ExperimentPublic:
    """Status, progress (rollouts done / total) with an ETA, errors, links to results."""
    service = _service(request)
    row = await _row(request, experiment_id, account)
    plots = await asyncio.to_thread(service.store.plot_names, experiment_id)
    return public(service, row, plots)


@router.delete(
    "/{experiment_id}",
    status_code=202,
    responses={
        **NOT_FOUND,
        409: {"model": ErrorOut, "description": "The experiment is not queued or running."},
    },
    summary="Cancel an experiment",
)
async def cancel_experiment(
    experiment_id: str, request: Request, account: Caller
) -> ExperimentPublic:
    """Cancel a queued or running experiment (its workers stop within about half a second)."""
    service = _service(request)
    row = await _row(request, experiment_id, account)
    if row.status not in ACTIVE or not await asyncio.to_thread(service.cancel, experiment_id):
        raise HTTPException(409, f"experiment {experiment_id} is {row.status}; not cancelled")
    return public(service, await _row(request, experiment_id, account))


@router.get(
    "/{experiment_id}/curves",
    responses={
        **NOT_FOUND,
        **NOT_DONE,
        200: {
            "description": "JSON (default) or, with ?format=csv, the text of curves.csv "
            "exactly as ``coachlab experiment`` writes it for the same spec and seed.",
            "content": {"text/csv": {"schema": {"type": "string"}}},
        },
    },
    summary="Learning curves",
)
async def get_curves(
    experiment_id: str,
    request: Request,
    account: Caller,
    format: Annotated[Literal["json", "csv"], Query(description="json or csv")] = "json",
) -> CurvesPublic:
    """Every (agent, eta, run, rollout) cost, mean-policy cost and feedback count."""
    service, row = await _done(request, experiment_id, account)
    text = await asyncio.to_thread(service.store.curves, experiment_id, format)
    if text is None:
        raise _not_done(row)
    if format == "csv":
        return PlainTextResponse(  # type: ignore[return-value]
            text,
            media_type="text/csv",
            headers={"Content-Disposition": f'attachment; filename="{experiment_id}.csv"'},
        )
    return Response(text, media_type="application/json")  # type: ignore[return-value]


@router.get(
    "/{experiment_id}/summary",
    responses={**NOT_FOUND, **NOT_DONE},
    summary="summary.json",
)
async def get_summary(experiment_id: str, request: Request, account: Caller) -> SummaryPublic:
    """Final costs, rollouts to the threshold and speed-ups vs pure PS, per eta."""
    _, row = await _done(request, experiment_id, account)
    if row.summary is None:
        raise _not_done(row)
    return SummaryPublic.model_validate(row.summary)


@router.get(
    "/{experiment_id}/plots",
    responses={**NOT_FOUND, **NOT_DONE},
    summary="Plot names",
)
async def list_plots(experiment_id: str, request: Request, account: Caller) -> PlotList:
    """Names usable in ``/plots/{name}.png`` (one per eta, executed and mean-policy cost)."""
    service, row = await _done(request, experiment_id, account)
    return PlotList(plots=await asyncio.to_thread(service.store.plot_names, experiment_id))


@router.get(
    "/{experiment_id}/plots/{name}.png",
    response_class=Response,
    responses={
        404: {"model": ErrorOut, "description": "No such experiment or plot."},
        **NOT_DONE,
        200: {"content": {"image/png": {}}, "description": "The plot."},
    },
    summary="One plot as PNG",
)
async def get_plot(experiment_id: str, name: str, request: Request, account: Caller) -> Response:
    """Mean ± std of cost per rollout for every agent at one eta."""
    service, row = await _done(request, experiment_id, account)
    png = await asyncio.to_thread(service.store.plot, experiment_id, name)
    if png is None:
        names = await asyncio.to_thread(service.store.plot_names, experiment_id)
        raise HTTPException(404, f"no plot {name!r}; plots: {', '.join(names)}")
    return Response(png, media_type="image/png")


@teacher_router.post(
    "/api/sessions/{session_id}/simulated-teacher",
    status_code=201,
    dependencies=[Depends(session_access)],
    responses={
        404: {"model": ErrorOut, "description": "No live session with this id (or not yours)."},
        409: {"model": ErrorOut, "description": "The session has finished."},
    },
    summary="Mark a live session as taught by a simulated teacher",
)
async def mark_simulated(
    session_id: str, body: SimulatedTeacherIn, request: Request
) -> SimulatedTeacherPublic:
    """Record a simulated teacher (with the websocket's access check).

    A study's session needs a researcher's credentials (its participant is blinded); without
    them it looks exactly like an unknown one.

    ``coachlab teacher`` calls this before it connects, so logs and exports can tell
    simulated from human teaching (table ``simulated_teachers``).
    """
    service = _service(request)
    live = request.app.state.manager.get(session_id)
    if live is None:
        raise HTTPException(404, f"no session {session_id!r}")  # as session_access says
    if live.session.is_finished:
        raise HTTPException(409, f"session {session_id} has finished")
    writer: BatchWriter = request.app.state.writer
    await asyncio.to_thread(writer.flush)  # the session row must exist (foreign key)
    config = body.model_dump(exclude={"client"})
    created = await asyncio.to_thread(service.store.mark_simulated, session_id, body.client, config)
    return SimulatedTeacherPublic(
        session_id=session_id, created_at=created, client=body.client, config=config
    )


@teacher_router.get(
    "/api/sessions/{session_id}/simulated-teacher",
    dependencies=[Depends(session_access)],
    responses={
        404: {
            "model": ErrorOut,
            "description": "No such session, not yours, or not taught by a simulated teacher.",
        }
    },
    summary="The simulated teachers of a session",
)
async def get_simulated(session_id: str, request: Request) -> list[SimulatedTeacherPublic]:
    """Every simulated teacher that drove this session (404: it was taught by a person)."""
    service = _service(request)
    rows = await asyncio.to_thread(service.store.simulated_teachers, session_id)
    if not rows:
        # The same answer as an unknown or unreachable session (session_access).
        raise HTTPException(404, f"no session {session_id!r}")
    return [
        SimulatedTeacherPublic(
            session_id=r.session_id, created_at=r.created_at, client=r.client, config=r.config
        )
        for r in rows
    ]


def build_router() -> APIRouter:
    """The routers to include in the app."""
    out = APIRouter()
    out.include_router(router)
    out.include_router(teacher_router)
    return out


def _invalid(loc: tuple[str, ...], message: str) -> HTTPException:
    """A 422 in FastAPI's validation-error shape."""
    return HTTPException(422, [{"loc": list(loc), "msg": message, "type": "value_error"}])
