"""Make ``release-0.1.sqlite``: a database as coachlab 0.1 (commit 46ab516) left it, with rows.

Run once, at that release's schema: ``python tests/storage/data/make_release_db.py``. The rows
come from the real server (a live session with key presses; a study with two invited
participants, one of whom consented and ran a condition); the file is then built the way release
0.1's ``open_engine`` built every database (``Base.metadata.create_all`` plus the
``schema_info`` version row, no Alembic revision) and the rows copied in.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import httpx
from sqlalchemy import MetaData, create_engine, insert, select
from websockets.sync.client import connect

from coachlab.server.runner import ServerThread
from coachlab.server.settings import Settings
from coachlab.storage.db import target_metadata

OUT = Path(__file__).with_name("release-0.1.sqlite")
ADMIN = "fixture-admin"
AUTH = {"Authorization": f"Bearer {ADMIN}"}
STUDY = """
name: release fixture
consent: ok
conditions:
  - {name: coach, agent: coach, episodes: 1, params: {max_steps: 15}}
questionnaires:
  - {name: tlx, kind: nasa_tlx}
"""


def _teach(srv: ServerThread, session_id: str, episodes: int, headers: dict[str, str]) -> None:
    with connect(f"{srv.ws_url}/ws/teach/{session_id}", additional_headers=headers) as ws:
        seen, deadline = 0, time.monotonic() + 20
        while seen < episodes and time.monotonic() < deadline:
            msg = json.loads(ws.recv(timeout=5))
            if msg["type"] == "episode_end":
                seen += 1
            if msg["type"] == "state" and msg["step"] in (3, 9):
                ws.send(json.dumps({"type": "key", "key": "ArrowRight", "action": "down"}))
                ws.send(json.dumps({"type": "key", "key": "ArrowRight", "action": "up"}))


def main() -> None:
    """Write :data:`OUT`."""
    with tempfile.TemporaryDirectory() as tmp:
        settings = Settings(port=0, data_dir=Path(tmp), viser=False, admin_token=ADMIN)
        with ServerThread(settings) as srv:
            r = httpx.post(
                srv.url + "/api/sessions",
                json={"task": "cartpole", "seed": 7, "max_steps": 30, "max_episodes": 2},
            )
            _teach(srv, r.json()["session_id"], 2, {})
            study = httpx.post(
                srv.url + "/api/studies", content=STUDY,
                headers={**AUTH, "content-type": "application/yaml"},
            ).json()  # fmt: skip
            p = httpx.post(
                f"{srv.url}/api/studies/{study['id']}/participants", json={"n": 2}, headers=AUTH
            ).json()["participants"][0]
            pc = httpx.Client(base_url=srv.url, headers={"X-Participant-Token": p["token"]})
            pc.post("/api/participant/consent", json={"agree": True})
            run = pc.post("/api/participant/start").json()
            _teach(srv, run["session_id"], 1, {"X-Participant-Token": p["token"]})
        source = create_engine(settings.resolved_database_url())
        OUT.unlink(missing_ok=True)
        legacy = create_engine(f"sqlite:///{OUT}")
        metadata = target_metadata()
        metadata.create_all(legacy)  # exactly what release 0.1's open_engine did
        rows = MetaData()
        rows.reflect(source)
        with source.connect() as src, legacy.begin() as dst:
            for table in metadata.sorted_tables:
                data = [dict(r._mapping) for r in src.execute(select(rows.tables[table.name]))]
                if data:
                    dst.execute(insert(table), data)
                print(f"{table.name}: {len(data)} rows", file=sys.stderr)


if __name__ == "__main__":
    main()
