"""Loopback ports for the servers tests and benchmarks start, without races for the port.

A port found free (:func:`free_port`) and released can be taken by another process before the
server meant for it binds it: parallel test workers and benchmarks start servers at once. Two
ways out, one per kind of server:

- **Ours** (uvicorn, ``coachlab serve``): the caller binds the socket itself
  (:func:`bound_socket`) and hands it over, in this process (``uvicorn.Server.run(sockets)``) or
  to a child by its file descriptor (``coachlab serve --fd N``); the port is never released.
- **Others** (Caddy, nginx, PostgreSQL), which bind their own ports: :func:`retry_when_taken`
  starts them again on new ports while a start fails because a port was taken (their log says
  so: :func:`is_port_taken`); :func:`start_process` starts such a process and tells that failure
  apart.
"""

from __future__ import annotations

import socket
import subprocess
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TypeVar

T = TypeVar("T")

#: strerror(EADDRINUSE) on Linux, as Caddy ("bind: address already in use"), nginx ("bind() to
#: 127.0.0.1:8443 failed (98: Address already in use)"), PostgreSQL ("could not bind IPv4
#: address ...: Address already in use") and Python ("[Errno 98] Address already in use") log it.
ADDRESS_IN_USE = "address already in use"


class PortTaken(RuntimeError):
    """A server could not bind its port: another process had taken it."""


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free right now (and may not be a moment later: see the module)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def bound_socket(host: str = "127.0.0.1") -> socket.socket:
    """A TCP socket bound to a port the OS picked, for a server to listen on.

    Whoever serves on it calls ``listen`` (asyncio's ``create_server(sock=...)`` does); its port
    is ``sock.getsockname()[1]``. Pass ``sock.fileno()`` to a child in ``pass_fds``.
    """
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind((host, 0))
    return sock


def is_port_taken(log: str) -> bool:
    """Whether a server's log says it could not bind a port (:data:`ADDRESS_IN_USE`)."""
    return ADDRESS_IN_USE in log.lower()


def retry_when_taken(start: Callable[[], T], *, attempts: int = 5) -> T:
    """``start()``, again while it raises :class:`PortTaken`; its result.

    ``start`` picks its ports anew on each call (e.g. with :func:`free_port`).

    Raises:
        PortTaken: When every one of ``attempts`` starts found a port taken.
    """
    for attempt in range(attempts):
        try:
            return start()
        except PortTaken:
            if attempt == attempts - 1:
                raise
    raise AssertionError("unreachable")  # pragma: no cover - attempts >= 1


def start_process(
    command: Sequence[str],
    *,
    log: Path,
    is_ready: Callable[[], bool],
    timeout_s: float,
    env: Mapping[str, str] | None = None,
    pass_fds: Sequence[int] = (),
    poll_s: float = 0.2,
) -> subprocess.Popen[bytes]:
    """Start ``command`` (its output into ``log``) and wait until ``is_ready()``.

    ``pass_fds``: file descriptors the process inherits (a :func:`bound_socket` to serve on).

    Raises:
        PortTaken: The process exited and its log says a port was taken.
        RuntimeError: It exited otherwise, or was not ready within ``timeout_s`` (with its log).
    """
    with log.open("wb") as out:
        proc = subprocess.Popen(
            command, env=env, stdout=out, stderr=subprocess.STDOUT, pass_fds=pass_fds
        )
    deadline = time.monotonic() + timeout_s
    while not is_ready():
        if proc.poll() is not None or time.monotonic() > deadline:
            if proc.poll() is None:
                proc.kill()
            proc.wait()
            text = log.read_text(errors="replace")
            error = PortTaken if is_port_taken(text) else RuntimeError
            raise error(f"{Path(command[0]).name} did not come up:\n{text}")
        time.sleep(poll_s)
    return proc


def stop_process(proc: subprocess.Popen[bytes], timeout_s: float = 10.0) -> None:
    """SIGTERM, then SIGKILL after ``timeout_s`` seconds."""
    proc.terminate()
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
