"""Suite-wide fixtures: ``figures`` records a test's measured numbers for the docs.

Tests marked ``reliability`` call ``figures(name=value, ...)`` with what they measured (rows
sent, stored, lost, inputs tried ...). When ``COACHLAB_FIGURES`` names a file, the run writes
every recorded figure there with the test's docstring and outcome; ``python -m
coachlab.bench.reliability`` runs those tests that way and renders ``docs/reliability.md`` from
the file, so no number in that document is typed by hand.

Tests marked ``exclusive`` run alone when the suite runs on pytest-xdist workers (``make test``):
load tests whose real-time clients need the machine to keep up wait until the other workers'
running tests end, and those workers start no test until they are done (a readers-writer lock
on a file the run's workers share).

``pg_url`` / ``new_pg_db``: a throwaway PostgreSQL cluster for the tests that need one (one
per test module); skips with the reason when PostgreSQL's binaries (Debian package
``postgresql``) or the ``psycopg`` driver are missing (``.ci/run`` installs both).
"""

from __future__ import annotations

import contextlib
import fcntl
import importlib.util
import json
import os
import secrets
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from coachlab.bench.pgcluster import PgCluster, PostgresMissing

_RECORDED: dict[str, dict[str, Any]] = {}


@pytest.fixture
def figures(request: pytest.FixtureRequest):
    """Record measured numbers of this test: ``figures(n_sent=..., n_lost=0)``."""
    # Carried in the test's reports (user_properties): under pytest-xdist the reports reach the
    # controller, which alone writes the file, so the workers' figures end up in one place.
    values: dict[str, Any] = {}
    doc = (request.node.function.__doc__ or "").strip()
    request.node.user_properties.append(("figures", {"doc": doc, "figures": values}))

    def record(**new: Any) -> None:
        values.update(new)

    return record


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    for name, value in report.user_properties:
        if name == "figures":
            entry = _RECORDED.setdefault(report.nodeid, {**value, "outcome": None})
            entry["figures"] = value["figures"]
            if report.when == "call" or report.outcome != "passed":
                entry["outcome"] = report.outcome


def pytest_sessionfinish(session: pytest.Session) -> None:
    out = os.environ.get("COACHLAB_FIGURES")
    is_xdist_worker = hasattr(session.config, "workerinput")
    if out and _RECORDED and not is_xdist_worker:
        Path(out).write_text(json.dumps(_RECORDED, indent=1, sort_keys=True) + "\n")


@contextlib.contextmanager
def _run_lock(folder: Path, *, is_exclusive: bool) -> Iterator[None]:
    """Hold the run's lock: shared by ordinary tests, alone by an ``exclusive`` one.

    A turnstile in front of the lock keeps a waiting exclusive test from being starved: once it
    holds the turnstile, no worker takes the shared lock anew (flock alone would let the other
    workers' overlapping tests hold it for ever).
    """
    with (
        (folder / "turnstile.lock").open("a") as turnstile,
        (folder / "tests.lock").open("a") as tests,
    ):
        fcntl.flock(turnstile, fcntl.LOCK_EX)
        try:
            fcntl.flock(tests, fcntl.LOCK_EX if is_exclusive else fcntl.LOCK_SH)
        finally:
            if not is_exclusive:
                fcntl.flock(turnstile, fcntl.LOCK_UN)
        try:
            yield
        finally:
            fcntl.flock(tests, fcntl.LOCK_UN)
            fcntl.flock(turnstile, fcntl.LOCK_UN)


@pytest.hookimpl(wrapper=True, tryfirst=True)  # outermost: waiting is not the test's timeout
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None) -> Iterator[None]:
    if not hasattr(item.config, "workerinput"):  # one process: every test runs alone anyway
        return (yield)
    # Every worker's base temp dir is popen-gw<N> in the one folder of this run.
    folder = item.config._tmp_path_factory.getbasetemp().parent
    with _run_lock(folder, is_exclusive=item.get_closest_marker("exclusive") is not None):
        return (yield)


@pytest.fixture(scope="session", autouse=True)
def _kernels_compiled_once(request: pytest.FixtureRequest, tmp_path_factory) -> None:
    """Under xdist, one worker compiles the tasks' kernels into numba's disk cache first.

    From a cold cache (a fresh clone) every worker, and the warming child process of every
    server they start (server/app.py ``_warm_kernels``), would compile the same kernels at once
    (about 40 s of CPU each); behind this lock the first worker compiles them and the others
    load them from the cache when they need them.
    """
    if not hasattr(request.config, "workerinput") or importlib.util.find_spec("numba") is None:
        return
    from coachlab.sims.registry import make, task_names  # noqa: PLC0415
    from coachlab.teaching.episodes import warm_kernel  # noqa: PLC0415

    folder = tmp_path_factory.getbasetemp().parent
    with (folder / "kernels.lock").open("a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (folder / "kernels.warm").exists():
            for name in task_names():
                warm_kernel(make(name))
            (folder / "kernels.warm").touch()


def _cluster() -> PgCluster:
    """A started throwaway cluster (fsync off: no test measures it); skips when none can be."""
    try:
        cluster = PgCluster(fsync=False)
    except PostgresMissing as exc:
        pytest.skip(str(exc))
    cluster.start()
    return cluster


@pytest.fixture(scope="module")
def pg_url() -> Iterator[str]:
    """URL of the ``postgres`` database of a fresh cluster on a loopback port."""
    cluster = _cluster()
    try:
        yield cluster.url
    finally:
        cluster.remove()


@pytest.fixture
def pg_cluster() -> Iterator[PgCluster]:
    """A fresh running cluster of this test's own, which the test may stop and start."""
    cluster = _cluster()
    try:
        yield cluster
    finally:
        cluster.remove()


@pytest.fixture
def new_pg_db(pg_url: str) -> Callable[[], str]:
    """Make a new empty database in the cluster; returns its URL."""
    from sqlalchemy import create_engine, text  # noqa: PLC0415

    def make() -> str:
        name = "t_" + secrets.token_hex(6)
        admin = create_engine(pg_url, isolation_level="AUTOCOMMIT")
        with admin.connect() as conn:
            conn.execute(text(f"CREATE DATABASE {name}"))
        admin.dispose()
        return pg_url.rsplit("/", 1)[0] + "/" + name

    return make
