"""Suite-wide fixtures: ``figures`` records a test's measured numbers for the docs.

Tests marked ``reliability`` call ``figures(name=value, ...)`` with what they measured (rows
sent, stored, lost, inputs tried ...). When ``COACHLAB_FIGURES`` names a file, the run writes
every recorded figure there with the test's docstring and outcome; ``python -m
coachlab.bench.reliability`` runs those tests that way and renders ``docs/reliability.md`` from
the file, so no number in that document is typed by hand.

``pg_url`` / ``new_pg_db``: a throwaway PostgreSQL cluster for the tests that need one (one
per test module); skips with the reason when PostgreSQL's binaries (Debian package
``postgresql``) or the ``psycopg`` driver are missing (``.ci/run`` installs both).
"""

from __future__ import annotations

import glob
import importlib.util
import json
import os
import secrets
import shutil
import socket
import subprocess
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

_RECORDED: dict[str, dict[str, Any]] = {}


@pytest.fixture
def figures(request: pytest.FixtureRequest):
    """Record measured numbers of this test: ``figures(n_sent=..., n_lost=0)``."""
    entry = _RECORDED.setdefault(
        request.node.nodeid,
        {"doc": (request.node.function.__doc__ or "").strip(), "figures": {}, "outcome": None},
    )

    def record(**values: Any) -> None:
        entry["figures"].update(values)

    return record


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    entry = _RECORDED.get(report.nodeid)
    if entry is not None and (report.when == "call" or report.outcome != "passed"):
        entry["outcome"] = report.outcome


def pytest_sessionfinish(session: pytest.Session) -> None:
    out = os.environ.get("COACHLAB_FIGURES")
    if out and _RECORDED:
        Path(out).write_text(json.dumps(_RECORDED, indent=1, sort_keys=True) + "\n")


BINARIES = sorted(glob.glob("/usr/lib/postgresql/*/bin"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def pg_url() -> Iterator[str]:
    """URL of the ``postgres`` database of a fresh cluster on a loopback port."""
    if importlib.util.find_spec("psycopg") is None:
        pytest.skip("the psycopg driver is not installed (coachlab[postgres])")
    if not BINARIES:
        pytest.skip("PostgreSQL is not installed (apt postgresql)")
    bindir = BINARIES[-1]
    # Not under pytest's tmp dir: that is private to root, and the server runs as `postgres`.
    root = Path(tempfile.mkdtemp(prefix="coachlab-pg-"))
    data = root / "data"
    # PostgreSQL refuses to run as root: run the cluster as the `postgres` system user.
    as_user = ["runuser", "-u", "postgres", "--"] if os.geteuid() == 0 else []
    if as_user:
        shutil.chown(root, "postgres")
    port = _free_port()
    subprocess.run(
        [*as_user, f"{bindir}/initdb", "-D", str(data), "-U", "coachlab", "--auth=trust"],
        check=True, capture_output=True,
    )  # fmt: skip
    opts = f"-p {port} -k {root} -c listen_addresses=127.0.0.1 -c fsync=off"
    subprocess.run(
        [*as_user, f"{bindir}/pg_ctl", "-D", str(data), "-o", opts, "-w", "-l",
         str(root / "log"), "start"],
        check=True, capture_output=True,
    )  # fmt: skip
    try:
        yield f"postgresql+psycopg://coachlab@127.0.0.1:{port}/postgres"
    finally:
        subprocess.run(
            [*as_user, f"{bindir}/pg_ctl", "-D", str(data), "-m", "fast", "stop"],
            capture_output=True,
        )  # fmt: skip
        shutil.rmtree(root, ignore_errors=True)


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
