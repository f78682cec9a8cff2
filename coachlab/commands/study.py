"""``coachlab study``: validate, create, list, invite participants to and export user studies.

Works on the database directly (the same default as ``coachlab serve``: ``./data/coachlab.db``,
or ``--db`` / ``COACHLAB_DATABASE_URL``), so a study can be prepared before the server runs.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from coachlab.cli import UsageError, add_db_option, database_url


def add_parser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register the sub-command and its actions."""
    p = subparsers.add_parser(
        "study",
        help="create and manage user studies",
        description="Create user studies from YAML/JSON files, invite participants (one link "
        "each) and export the data. See docs/studies.md for the file format.",
    )
    add_db_option(p)
    # --db also after the action (``study create x.yaml --db ...``); SUPPRESS keeps the one
    # given before the action when it is not repeated after it.
    db = argparse.ArgumentParser(add_help=False)
    add_db_option(db, default=argparse.SUPPRESS)
    actions = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    v = actions.add_parser("validate", help="check a study file without storing it", parents=[db])
    v.add_argument("file", type=Path)
    c = actions.add_parser("create", help="create a study from a YAML/JSON file", parents=[db])
    c.add_argument("file", type=Path)
    actions.add_parser("list", help="list the studies", parents=[db])
    i = actions.add_parser("invite", help="add participants and print their invite links",
                           parents=[db])  # fmt: skip
    i.add_argument("study", help="study id or name")
    i.add_argument("-n", type=int, default=1, help="number of participants (1)")
    i.add_argument("--base-url", default="http://127.0.0.1:8000", help="server URL for the links")
    k = actions.add_parser("link", help="print the open study link for a recruitment platform",
                           parents=[db])  # fmt: skip
    k.add_argument("study", help="study id or name")
    k.add_argument("--base-url", default="http://127.0.0.1:8000", help="server URL for the link")
    e = actions.add_parser("export", help="write a study's zip (CSV + JSONL + manifest)",
                           parents=[db])  # fmt: skip
    e.add_argument("study", help="study id or name")
    e.add_argument("-o", "--output", type=Path, default=None, help="zip path (<name>.zip)")
    p.set_defaults(func=run)


def _engine(args: argparse.Namespace) -> Any:
    from coachlab.storage.db import open_engine  # noqa: PLC0415

    return open_engine(database_url(args.db))


def _load(path: Path) -> Any:
    from coachlab.storage import studies as st  # noqa: PLC0415

    if not path.is_file():
        raise UsageError(f"{path}: no such file")
    try:
        return st.load_definition_text(path.read_text(encoding="utf-8"), source=str(path))
    except st.DefinitionError as exc:
        lines = [f"{path}: {e}" for e in exc.errors]
        raise UsageError("invalid study file\n  " + "\n  ".join(lines)) from None
    except UnicodeDecodeError:
        raise UsageError(f"{path}: not UTF-8 text") from None


def _advise(definition: Any) -> None:
    """Print the definition's advisories (valid, but probably not what is meant) to stderr."""
    for line in definition.advisories():
        print(f"warning: {line}", file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    """Carry out the chosen action."""
    from coachlab.storage import studies as st  # noqa: PLC0415

    if args.action == "validate":
        d = _load(args.file)
        print(f"{args.file}: ok — study {d.name!r}, {len(d.conditions)} conditions, "
              f"{d.counterbalance} order, {len(d.questionnaires)} questionnaires")  # fmt: skip
        _advise(d)
        return 0
    engine = _engine(args)
    try:
        if args.action == "create":
            d = _load(args.file)
            row = st.create_study(engine, d, source=args.file.read_text(encoding="utf-8"))
            print(f"created study {row.name!r}: id {row.id}, seed {row.seed}")
            _advise(d)
        elif args.action == "list":
            for row, counts in st.list_studies(engine):
                n = sum(counts.values())
                print(f"{row.id}  {row.status:6}  {n:4} participants  {row.name}")
        elif args.action == "invite":
            row = st.find_study(engine, args.study)
            new = st.add_participants(engine, row.id, args.n)
            base = args.base_url.rstrip("/")
            print(
                f"# {len(new)} invite link(s) for {row.name!r}; shown once (only hashes are kept)"
            )
            for n in new:
                print(f"{n.row.label}\t{' > '.join(n.row.order)}\t{base}/p/{n.token}")
        elif args.action == "link":
            row = st.find_study(engine, args.study)
            r = st.definition_of(row).recruitment
            if r is None:
                raise UsageError(f"study {row.name!r} has no recruitment section (no open link)")
            # Prolific replaces {{%NAME%}} with the participant's values.
            query = "&".join(f"{n}={{{{%{n}%}}}}" for n in (r.participant_param, r.study_param,
                                                            r.session_param))  # fmt: skip
            print(f"{args.base_url.rstrip('/')}/s/{row.id}?{query}")
        elif args.action == "export":
            from coachlab.storage.export import export_study  # noqa: PLC0415

            row = st.find_study(engine, args.study)
            out = args.output or Path(f"{row.name}.zip")
            t0 = time.perf_counter()
            with open(out, "wb") as f:
                manifest = export_study(engine, row.id, f)
            rows = sum(manifest["row_counts"].values())
            print(f"wrote {out}: {rows} rows in {time.perf_counter() - t0:.2f} s", file=sys.stderr)
    except st.StudyError as exc:
        raise UsageError(str(exc)) from None
    finally:
        engine.dispose()
    return 0
