"""Every database command reaches the same database: ``--db`` (URL or file) or the server's."""

from __future__ import annotations

import io
import sqlite3

import pytest

from coachlab.cli import DB_HELP, build_parser, main

#: The sub-commands that open a database (each has ``--db``).
DATABASE_COMMANDS = ("db", "replay", "serve", "study", "user")


def _help_of_db(command: str) -> str:
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    parser = sub.choices[command]  # type: ignore[index]
    return next(a.help for a in parser._actions if "--db" in a.option_strings)


@pytest.mark.parametrize("command", DATABASE_COMMANDS)
def test_every_database_command_says_the_same_about_db(command):
    assert _help_of_db(command) == DB_HELP
    assert "COACHLAB_DATABASE_URL" in DB_HELP


def _accounts(path) -> list[str]:
    with sqlite3.connect(path) as con:
        return [r[0] for r in con.execute("SELECT username FROM users")]


def test_a_bare_file_an_url_and_the_environment_name_one_database(tmp_path, monkeypatch, capsys):
    db = tmp_path / "sub" / "lab.db"  # a folder that does not exist yet
    monkeypatch.setattr("sys.stdin", io.StringIO("correct horse battery\n"))
    assert main(["user", "--db", str(db), "add", "alice", "--password-stdin"]) == 0
    assert _accounts(db) == ["alice"]

    # The same file by URL, and by the server's environment variable (no --db).
    monkeypatch.setattr("sys.stdin", io.StringIO("staple battery horse\n"))
    assert main(["user", "--db", f"sqlite:///{db}", "add", "bob", "--password-stdin"]) == 0
    monkeypatch.setenv("COACHLAB_DATABASE_URL", f"sqlite:///{db}")
    capsys.readouterr()
    assert main(["user", "list"]) == 0
    listed = capsys.readouterr().out
    assert "alice" in listed and "bob" in listed
    assert main(["study", "list"]) == 0
    assert main(["db", "current"]) == 0
    assert "current" in capsys.readouterr().out
    assert sorted(_accounts(db)) == ["alice", "bob"]
