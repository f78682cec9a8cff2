"""The compose stack without Docker: the file validated by Debian's ``docker-compose config``, and
the app container's own start command (Dockerfile CMD = deploy/start.sh) run against a real
PostgreSQL (a throwaway cluster, ``pg_url`` in tests/conftest.py). No image registry is
reachable here, so the images are not built (docs/deploy.md says so).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
import yaml

from coachlab.server.ports import bound_socket
from coachlab.server.settings import Settings

REPO = Path(__file__).resolve().parents[2]
COMPOSE = shutil.which("docker-compose")


def _project(tmp_path: Path, **env: str) -> Path:
    """A copy of the compose project with a .env made from .env.example plus ``env``."""
    shutil.copy(REPO / "docker-compose.yml", tmp_path / "docker-compose.yml")
    (tmp_path / "deploy").mkdir()
    shutil.copy(REPO / "deploy" / "Caddyfile", tmp_path / "deploy" / "Caddyfile")
    lines = (REPO / ".env.example").read_text().splitlines()
    out = []
    for line in lines:
        key = line.split("=", 1)[0]
        out.append(f"{key}={env.pop(key)}" if key in env else line)
    out += [f"{k}={v}" for k, v in env.items()]
    (tmp_path / ".env").write_text("\n".join(out) + "\n")
    return tmp_path


def _config(project: Path) -> subprocess.CompletedProcess[str]:
    if COMPOSE is None:
        pytest.skip(
            "docker-compose is not installed (apt-get install docker-compose; .ci/run does)"
        )
    return subprocess.run(
        [COMPOSE, "--project-directory", str(project), "-f", str(project / "docker-compose.yml"),
         "config"],
        capture_output=True, text=True, timeout=60, cwd=project,
    )  # fmt: skip


def test_compose_file_is_valid_and_wires_app_db_and_caddy(tmp_path):
    project = _project(tmp_path, POSTGRES_PASSWORD="pw-123", COACHLAB_ADMIN_TOKEN="tok-456")
    r = _config(project)
    assert r.returncode == 0, r.stderr
    print(r.stdout)  # the validation output (CI log)
    config = yaml.safe_load(r.stdout)
    services = config["services"]
    assert set(services) == {"app", "db", "caddy"}
    assert services["db"]["healthcheck"]["test"][-1].startswith("pg_isready")
    assert any(v.startswith("pgdata:") for v in services["db"]["volumes"])
    assert "pgdata" in config["volumes"]
    assert services["app"]["depends_on"]["db"]["condition"] == "service_healthy"
    assert services["caddy"]["depends_on"]["app"]["condition"] == "service_healthy"
    # Only Caddy publishes ports: the app (and its 3-D views) are reached through it.
    assert "ports" not in services["app"] and "ports" not in services["db"]
    assert {p["target"] for p in services["caddy"]["ports"]} == {80, 443}
    env = services["app"]["environment"]
    assert env["COACHLAB_DATABASE_URL"] == "postgresql+psycopg://coachlab:pw-123@db:5432/coachlab"
    assert env["COACHLAB_ADMIN_TOKEN"] == "tok-456"
    assert env["COACHLAB_ROOT_PATH"] == services["caddy"]["environment"]["COACHLAB_ROOT_PATH"]


@pytest.mark.parametrize("missing", ["POSTGRES_PASSWORD", "COACHLAB_ADMIN_TOKEN"])
def test_compose_refuses_to_run_without_a_secret(tmp_path, missing):
    secrets = {"POSTGRES_PASSWORD": "pw", "COACHLAB_ADMIN_TOKEN": "tok"}
    secrets[missing] = ""
    r = _config(_project(tmp_path, **secrets))
    assert r.returncode != 0
    assert f"set {missing}" in r.stderr


def test_env_example_documents_every_setting():
    text = (REPO / ".env.example").read_text()
    documented = set(re.findall(r"\bCOACHLAB_([A-Z_]+)=", text))
    fields = {name.upper() for name in Settings.model_fields}
    assert fields - documented == set(), "add these to .env.example"


def _start_command() -> Path:
    """The file the Dockerfile's CMD runs, found through its COPY line."""
    dockerfile = (REPO / "Dockerfile").read_text()
    cmd = json.loads(re.search(r"^CMD (\[.*\])$", dockerfile, re.M).group(1))
    copy = re.search(rf"^COPY (\S+) {re.escape(cmd[0])}$", dockerfile, re.M)
    assert copy is not None, "the CMD runs a file the Dockerfile copies in"
    return REPO / copy.group(1)


def _healthcheck() -> Path:
    dockerfile = (REPO / "Dockerfile").read_text()
    target = re.search(r'CMD \["python", "(\S+)"\]', dockerfile).group(1)
    return REPO / re.search(rf"^COPY (\S+) {re.escape(target)}$", dockerfile, re.M).group(1)


def test_container_start_command_serves_against_postgres(tmp_path, new_pg_db):
    url = new_pg_db()
    # The app serves on a socket this test bound (start.sh passes --fd on to coachlab serve),
    # so no other process can take the port first; the healthcheck reads COACHLAB_PORT.
    sock = bound_socket()
    port = sock.getsockname()[1]
    env = {
        **os.environ,
        "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}",
        "COACHLAB_DATABASE_URL": url,
        "COACHLAB_HOST": "127.0.0.1",
        "COACHLAB_PORT": str(port),
        "COACHLAB_DATA_DIR": str(tmp_path),
        "COACHLAB_ROOT_PATH": "/coachlab",
        "COACHLAB_ADMIN_TOKEN": "start-test-token",
        "COACHLAB_VISER": "false",
        "COACHLAB_FREE_SESSIONS": "on",
        "COACHLAB_LOG_LEVEL": "warning",
    }
    log = (tmp_path / "app.log").open("w")
    command = [str(_start_command()), "--fd", str(sock.fileno())]
    proc = subprocess.Popen(
        command, env=env, stdout=log, stderr=subprocess.STDOUT, pass_fds=[sock.fileno()]
    )
    base = f"http://127.0.0.1:{port}/coachlab"
    try:
        deadline = time.monotonic() + 60
        while True:
            health = subprocess.run([sys.executable, str(_healthcheck())], env=env,
                                    capture_output=True, timeout=10)  # fmt: skip
            if health.returncode == 0:
                break
            assert proc.poll() is None, (tmp_path / "app.log").read_text()
            assert time.monotonic() < deadline, "the app did not become healthy"
            time.sleep(0.5)
        # The start command migrated the empty database to the code's head.
        current = subprocess.run([sys.executable, "-m", "coachlab.cli", "db", "--db", url,
                                  "current"], capture_output=True, text=True)  # fmt: skip
        assert current.returncode == 0, current.stdout
        r = httpx.post(base + "/api/sessions", json={"task": "cartpole"},
                       headers={"Authorization": "Bearer start-test-token"})  # fmt: skip
        assert r.status_code == 201, r.text
        assert r.json()["teach_url"].startswith(base + "/teach/")
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            rc = proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            rc = None
        log.close()
        sock.close()
    # uvicorn shuts down gracefully on SIGTERM, then re-raises it (exit status -15).
    assert rc in (0, -signal.SIGTERM), (tmp_path / "app.log").read_text()
    from sqlalchemy import text  # noqa: PLC0415

    from coachlab.storage.db import open_engine  # noqa: PLC0415

    engine = open_engine(url)
    with engine.connect() as conn:
        status = conn.execute(text("SELECT status FROM teaching_sessions WHERE id = :i"),
                              {"i": r.json()["session_id"]}).scalar()  # fmt: skip
    engine.dispose()
    assert status == "closed", "the graceful shutdown closed the session and flushed its log"
