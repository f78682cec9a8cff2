"""Servers started for tests and benchmarks never lose their port to another process.

Each collision here is real: the test holds a port on purpose (a listening socket of its own)
and hands it to the server, as another test worker would have taken it in between.
"""

from __future__ import annotations

import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from coachlab.server.ports import (
    PortTaken,
    bound_socket,
    free_port,
    is_port_taken,
    retry_when_taken,
    start_process,
    stop_process,
)


@pytest.fixture
def held_port():
    """A loopback port this test holds (bound and listening): nobody else can bind it."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        sock.listen()
        yield sock.getsockname()[1]


def _answers(port: int) -> bool:
    try:
        return httpx.get(f"http://127.0.0.1:{port}/", timeout=1).status_code == 200
    except httpx.HTTPError:
        return False


def test_a_start_whose_port_was_taken_moves_on_to_a_new_port(tmp_path, held_port):
    # An external server binding its own port (python's http.server stands in for Caddy): the
    # first start is given the held port, as if another process had taken it after free_port.
    tried: list[int] = []
    logs: list[str] = []

    def start() -> tuple[subprocess.Popen[bytes], int]:
        port = held_port if not tried else free_port()
        tried.append(port)
        log = tmp_path / f"http{len(tried)}.log"
        command = [sys.executable, "-m", "http.server", "--bind", "127.0.0.1", str(port)]
        try:
            return start_process(
                command, log=log, is_ready=lambda: _answers(port), timeout_s=20, poll_s=0.05
            ), port
        finally:
            logs.append(log.read_text())

    proc, port = retry_when_taken(start)
    try:
        assert len(tried) == 2 and tried[0] == held_port and port == tried[1] != held_port
        assert "Address already in use" in logs[0]
        assert _answers(port)
    finally:
        stop_process(proc)


def test_a_start_that_fails_otherwise_is_not_retried(tmp_path):
    calls = []

    def start() -> subprocess.Popen[bytes]:
        calls.append(1)
        command = [sys.executable, "-c", "import sys; print('no config'); sys.exit(3)"]
        return start_process(command, log=tmp_path / "x.log", is_ready=lambda: False, timeout_s=20)

    with pytest.raises(RuntimeError, match="no config") as info:
        retry_when_taken(start)
    assert not isinstance(info.value, PortTaken)
    assert calls == [1]


def test_retry_gives_up_after_its_attempts():
    calls = []

    def start() -> None:
        calls.append(1)
        raise PortTaken("taken")

    with pytest.raises(PortTaken):
        retry_when_taken(start, attempts=3)
    assert len(calls) == 3


def test_a_process_not_ready_in_time_is_killed(tmp_path):
    command = [sys.executable, "-c", "import time; time.sleep(60)"]
    started = time.monotonic()
    with pytest.raises(RuntimeError, match="did not come up"):
        start_process(command, log=tmp_path / "x.log", is_ready=lambda: False, timeout_s=0.5)
    assert time.monotonic() - started < 30


def test_caddy_and_nginx_say_a_taken_port_the_way_is_port_taken_reads(tmp_path, held_port):
    """The real proxies' own words for a taken port (what the proxy tests' retries rely on)."""
    caddy, nginx = shutil.which("caddy"), shutil.which("nginx") or "/usr/sbin/nginx"
    if caddy is None or not Path(nginx).exists():
        pytest.skip("caddy and nginx are not both installed (.ci/run installs them)")
    (tmp_path / "nginx.conf").write_text(
        f"daemon off;\npid {tmp_path}/nginx.pid;\nerror_log stderr warn;\nevents {{}}\n"
        f"http {{ access_log off; client_body_temp_path {tmp_path}/body; "
        f"server {{ listen 127.0.0.1:{held_port}; return 200; }} }}\n"
    )
    commands = {
        "caddy": [caddy, "respond", "--listen", f"127.0.0.1:{held_port}", "hi"],
        "nginx": [nginx, "-p", str(tmp_path), "-c", str(tmp_path / "nginx.conf")],
    }
    for name, command in commands.items():
        log = tmp_path / f"{name}.log"
        with pytest.raises(PortTaken):
            start_process(command, log=log, is_ready=lambda: False, timeout_s=30)
        assert is_port_taken(log.read_text()), name


def test_serve_on_an_inherited_socket_keeps_the_port_across_a_restart(tmp_path):
    """``coachlab serve --fd``: the parent binds the port once; the server, and a second one
    after it, serve on it, and the port is never free for another process to take."""
    with bound_socket() as sock:
        port = sock.getsockname()[1]
        command = [sys.executable, "-m", "coachlab.cli", "serve", "--fd", str(sock.fileno())]
        command += ["--data-dir", str(tmp_path), "--no-viser", "--log-level", "warning"]

        def healthy() -> bool:
            try:
                return httpx.get(f"http://127.0.0.1:{port}/api/health", timeout=1).is_success
            except httpx.HTTPError:
                return False

        for i in range(2):
            log = tmp_path / f"serve{i}.log"
            proc = start_process(
                command, log=log, is_ready=healthy, timeout_s=60, pass_fds=[sock.fileno()]
            )
            stop_process(proc, timeout_s=30)
            assert f"http://127.0.0.1:{port}/" in log.read_text()  # the URL it printed
            # Between the two servers the port is still this process's: nobody can bind it.
            with socket.socket() as other, pytest.raises(OSError, match="in use"):
                other.bind(("127.0.0.1", port))


def test_serve_refuses_an_fd_that_is_no_bound_socket(tmp_path):
    with (tmp_path / "f").open("w") as f:
        fd = f.fileno()
        run = subprocess.run(
            [sys.executable, "-m", "coachlab.cli", "serve", "--fd", str(fd)],
            pass_fds=[fd],
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert run.returncode != 0
    assert f"--fd {fd} is not an open socket" in run.stderr
