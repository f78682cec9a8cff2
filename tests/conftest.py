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


class PgCluster:
    """A throwaway PostgreSQL cluster on a loopback port (``stop()``/``start()`` for outages)."""

    def __init__(self) -> None:
        if importlib.util.find_spec("psycopg") is None:
            pytest.skip("the psycopg driver is not installed (coachlab[postgres])")
        if not BINARIES:
            pytest.skip("PostgreSQL is not installed (apt postgresql)")
        self.bindir = BINARIES[-1]
        # Not under pytest's tmp dir: that is private to root, and the server runs as `postgres`.
        self.root = Path(tempfile.mkdtemp(prefix="coachlab-pg-"))
        self.data = self.root / "data"
        # PostgreSQL refuses to run as root: run the cluster as the `postgres` system user.
        self.as_user = ["runuser", "-u", "postgres", "--"] if os.geteuid() == 0 else []
        if self.as_user:
            shutil.chown(self.root, "postgres")
        self.port = _free_port()
        subprocess.run(
            [*self.as_user, f"{self.bindir}/initdb", "-D", str(self.data), "-U", "coachlab",
             "--auth=trust"],
            check=True, capture_output=True,
        )  # fmt: skip
        self.url = f"postgresql+psycopg://coachlab@127.0.0.1:{self.port}/postgres"

    def start(self) -> None:
        """Start the server and wait until it accepts connections."""
        opts = f"-p {self.port} -k {self.root} -c listen_addresses=127.0.0.1 -c fsync=off"
        subprocess.run(
            [*self.as_user, f"{self.bindir}/pg_ctl", "-D", str(self.data), "-o", opts, "-w",
             "-l", str(self.root / "log"), "start"],
            check=True, capture_output=True,
        )  # fmt: skip

    def stop(self) -> None:
        """Stop the server (fast: open connections are cut)."""
        subprocess.run(
            [*self.as_user, f"{self.bindir}/pg_ctl", "-D", str(self.data), "-m", "fast", "stop"],
            capture_output=True,
        )  # fmt: skip

    def remove(self) -> None:
        """Stop the server and delete the cluster."""
        self.stop()
        shutil.rmtree(self.root, ignore_errors=True)


@pytest.fixture(scope="module")
def pg_url() -> Iterator[str]:
    """URL of the ``postgres`` database of a fresh cluster on a loopback port."""
    cluster = PgCluster()
    cluster.start()
    try:
        yield cluster.url
    finally:
        cluster.remove()


@pytest.fixture
def pg_cluster() -> Iterator[PgCluster]:
    """A fresh running cluster of this test's own, which the test may stop and start."""
    cluster = PgCluster()
    cluster.start()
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
