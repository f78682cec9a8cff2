"""A throwaway PostgreSQL cluster on a loopback port, for the tests and the storage benchmark.

``initdb`` in a temp folder, the server on 127.0.0.1 only (and a Unix socket in that folder),
trust authentication for the user ``coachlab``; removed with its data. Used by
``tests/conftest.py`` (``pg_url``, ``pg_cluster``) and :mod:`coachlab.bench.storage`.
"""

from __future__ import annotations

import contextlib
import glob
import importlib.util
import os
import shutil
import subprocess
import tempfile
from collections.abc import Iterator
from pathlib import Path

from coachlab.server.ports import PortTaken, free_port, is_port_taken, retry_when_taken

#: Where Debian's ``postgresql`` package puts each major version's binaries.
BINARIES_GLOB = "/usr/lib/postgresql/*/bin"


class PostgresMissing(RuntimeError):
    """PostgreSQL's binaries or the psycopg driver are not installed."""


class PgCluster:
    """A throwaway PostgreSQL cluster on a loopback port (``stop()``/``start()`` for outages).

    Args:
        fsync: Whether the server syncs its writes to disk (off: faster, for tests that do not
            measure; the benchmark keeps it on, as a real server runs).
        prefix: Name prefix of its temp folder.

    Raises:
        PostgresMissing: With the reason (what to install).
    """

    def __init__(self, *, fsync: bool = True, prefix: str = "coachlab-pg-") -> None:
        if importlib.util.find_spec("psycopg") is None:
            raise PostgresMissing("the psycopg driver is not installed (coachlab[postgres])")
        binaries = sorted(glob.glob(BINARIES_GLOB))
        if not binaries:
            raise PostgresMissing("PostgreSQL is not installed (apt postgresql)")
        self.bindir = binaries[-1]
        self.fsync = fsync
        # Not under pytest's tmp dir: that is private to root, and the server runs as `postgres`.
        self.root = Path(tempfile.mkdtemp(prefix=prefix))
        self.data = self.root / "data"
        # PostgreSQL refuses to run as root: run the cluster as the `postgres` system user.
        self.as_user = ["runuser", "-u", "postgres", "--"] if os.geteuid() == 0 else []
        if self.as_user:
            shutil.chown(self.root, "postgres")
        self.port = 0  # picked by the first start
        self.has_started = False
        subprocess.run(
            [*self.as_user, f"{self.bindir}/initdb", "-D", str(self.data), "-U", "coachlab",
             "--auth=trust"],
            check=True, capture_output=True,
        )  # fmt: skip

    @property
    def url(self) -> str:
        """The URL of its ``postgres`` database."""
        return f"postgresql+psycopg://coachlab@127.0.0.1:{self.port}/postgres"

    def start(self) -> None:
        """Start the server and wait until it accepts connections.

        The first start moves to another free port while the one picked was taken meanwhile
        (parallel test workers pick ports too); a restart keeps the port its clients know.

        Raises:
            subprocess.CalledProcessError: It did not start (not for a taken port).
        """
        if self.has_started:
            self._start_on(self.port)
        else:
            retry_when_taken(lambda: self._start_on(free_port()))
        self.has_started = True

    def _start_on(self, port: int) -> None:
        """``pg_ctl start`` on ``port``.

        Raises:
            PortTaken: The server's log says the port was taken.
            subprocess.CalledProcessError: It did not start for another reason.
        """
        self.port = port
        log = self.root / "log"
        seen = log.stat().st_size if log.exists() else 0  # pg_ctl appends: read this start's
        opts = f"-p {port} -k {self.root} -c listen_addresses=127.0.0.1"
        if not self.fsync:
            opts += " -c fsync=off"
        run = subprocess.run(
            [*self.as_user, f"{self.bindir}/pg_ctl", "-D", str(self.data), "-o", opts, "-w",
             "-l", str(log), "start"],
            capture_output=True,
        )  # fmt: skip
        if run.returncode != 0:
            with log.open("rb") as f:
                f.seek(seen)
                if is_port_taken(f.read().decode(errors="replace")):
                    raise PortTaken(f"PostgreSQL: port {port} was taken")
            run.check_returncode()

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


@contextlib.contextmanager
def throwaway_postgres(*, fsync: bool = True, prefix: str = "coachlab-pg-") -> Iterator[str]:
    """A running :class:`PgCluster`, removed on exit; yields its URL.

    Raises:
        PostgresMissing: With the reason (what to install).
    """
    cluster = PgCluster(fsync=fsync, prefix=prefix)
    try:
        cluster.start()
        yield cluster.url
    finally:
        cluster.remove()
