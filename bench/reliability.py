"""Reliability figures: run the fault, load and attack tests and write ``docs/reliability.md``.

``python -m coachlab.bench.reliability`` runs every test marked ``reliability`` (a real server
process killed with SIGKILL, a load of 30 sessions, reconnect storms, a poison row, fuzzing ...)
with ``COACHLAB_FIGURES`` set, so each test records what it measured; the figures are stored in
``docs/results/reliability.json`` and the document is rendered from them. ``--render`` only
re-renders the document from the stored figures (a test checks the document is current), so
no number in it is typed by hand.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
FIGURES = ROOT / "docs" / "results" / "reliability.json"
DOC = ROOT / "docs" / "reliability.md"

INTRO = """\
# Reliability

What the server was put through, and what it lost: every figure below was recorded by the test
named beside it in its latest run, with `python -m coachlab.bench.reliability` (which runs
`pytest -m reliability` and renders this page from `docs/results/reliability.json`). A test
fails when anything it guards is lost, so a "passed" row means the figures held.

What "stored" means: a key press is acknowledged twice, `feedback_ack` when the server has it
and `stored` once the database committed it (SQLite with `synchronous=FULL`, or PostgreSQL).
The page shows keys that are not yet stored. The tests count a key as lost when it was
reported stored and is not in the database afterwards.
"""


SECURITY = """\
## Security

What guards the edge (the attack tests above check each; their figures are in the table):

- **Who may start sessions.** Free sessions (outside a study) are open to this machine only by
  default (`COACHLAB_FREE_SESSIONS=local`: loopback clients not behind a proxy); anyone else
  needs a researcher credential (`token`), or nobody (`off`, forced by production mode). They
  may take at most `max_sessions - reserved_study_sessions` live slots, one address at most
  `max_free_sessions_per_client`, and close after `free_idle_timeout` without a viewer (they
  resume from the log). Study participants always find their reserved slots.
- **One access check** (`server/auth.py`): researchers by the bootstrap admin token, an
  account's API token (Bearer / `X-Admin-Token`, never a URL) or login cookie (a row of
  `login_sessions`, so it survives a restart); admins see every study, researchers their own.
  Participants by their invite token. Study sessions, their exports and simulated-teacher
  records answer everyone else exactly like unknown ids (404 / close 4404).
- **Throttle** (`limits`, moving window): `auth_failures_per_minute` wrong logins, Bearer
  tokens or invite tokens per address (and wrong passwords per user name), then 429.
- **Browser edge:** websockets refuse a foreign `Origin`; the `Host` header must be one the
  server serves (links come from `COACHLAB_PUBLIC_URL` when set); every response carries a
  CSP (own origin, inline scripts by hash, framed only by own pages), `X-Frame-Options:
  SAMEORIGIN`, `X-Content-Type-Options: nosniff`, HSTS in production; cookies are HTTP-only,
  SameSite and, in production, Secure.
- **Logs:** the access log replaces invite tokens, session and other ids and secret query
  values by short fingerprints; a generated admin token goes to `<data_dir>/admin-token`
  (owner-only), not the log.
- **Production mode** (`COACHLAB_ENV=production`) refuses to start with an empty, default or
  short admin token or without `COACHLAB_PUBLIC_URL`, and says so without echoing the value.
"""


def _value(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


def render(figures: dict[str, dict[str, Any]]) -> str:
    """The document for a figures file's content (deterministic: sorted by test id)."""
    lines = [INTRO]
    n_passed = sum(e["outcome"] == "passed" for e in figures.values())
    lines.append(f"Latest run: {n_passed} of {len(figures)} tests passed.\n")
    lines.append("| test | what it does | figures | outcome |")
    lines.append("|---|---|---|---|")
    for nodeid in sorted(figures):
        entry = figures[nodeid]
        doc = " ".join(entry["doc"].split()).replace("|", "\\|")
        figs = "<br>".join(f"{k} = {_value(v)}" for k, v in sorted(entry["figures"].items()))
        name = nodeid.split("::", 1)[-1]
        path = nodeid.split("::", 1)[0]
        lines.append(f"| `{name}` ({path}) | {doc} | {figs or '–'} | {entry['outcome']} |")
    lines += ["", SECURITY.rstrip()]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Run the reliability tests (or only re-render) and write the document."""
    parser = argparse.ArgumentParser(
        prog="python -m coachlab.bench.reliability",
        description="Run the tests marked 'reliability' (real server processes on loopback, "
        "bounded in time) and regenerate docs/reliability.md from the figures they record.",
    )
    parser.add_argument(
        "--render", action="store_true", help="only re-render the document from stored figures"
    )
    args = parser.parse_args(argv)
    if not args.render:
        FIGURES.parent.mkdir(parents=True, exist_ok=True)
        env = os.environ | {"COACHLAB_FIGURES": str(FIGURES)}
        cmd = [sys.executable, "-m", "pytest", "-m", "reliability", "-q", "-p", "no:cacheprovider"]
        rc = subprocess.run(cmd, cwd=ROOT, env=env, check=False).returncode
        if rc not in (0, 1):
            print(f"pytest exited with {rc}; the document was not updated", file=sys.stderr)
            return rc
    DOC.write_text(render(json.loads(FIGURES.read_text())))
    print(f"wrote {DOC.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
