"""Researcher accounts (issue 13 item 4): argon2id hashes, logins that survive a restart, API
tokens, researchers who see only their own studies, ``coachlab user``; production mode (item 5).
"""

from __future__ import annotations

import subprocess
import sys

import httpx
import pytest
from argon2 import PasswordHasher
from sqlalchemy import select
from sqlalchemy.orm import Session

from coachlab.server.runner import ServerThread
from coachlab.server.settings import Settings
from coachlab.storage import users
from coachlab.storage.db import open_engine
from coachlab.storage.models import LoginSessionRow, UserRow

ADMIN = "accounts-test-admin-token"
STUDY = "name: {name}\nconsent: ok\nconditions:\n  - {{name: a, agent: coach, episodes: 1}}\n"


def test_passwords_are_argon2id_hashes_and_verify(tmp_path):
    engine = open_engine(f"sqlite:///{tmp_path / 'u.db'}")
    users.add_user(engine, "alice", "correct horse battery")
    with Session(engine) as db:
        stored = db.scalar(select(UserRow.password_hash).where(UserRow.username == "alice"))
    assert stored.startswith("$argon2id$") and "correct horse" not in stored
    assert PasswordHasher().verify(stored, "correct horse battery")  # an independent verifier
    assert users.verify_password(engine, "alice", "correct horse battery").role == "researcher"
    assert users.verify_password(engine, "alice", "wrong password!") is None
    assert users.verify_password(engine, "nobody", "correct horse battery") is None
    for bad in (("alice", "another password"), ("bad name!", "long enough pw"), ("bob", "short")):
        with pytest.raises(users.UserError):
            users.add_user(engine, *bad)
    with pytest.raises(users.UserError, match="role"):
        users.add_user(engine, "carol", "long enough pw", role="root")


def make_study(srv, name: str, headers: dict) -> httpx.Response:
    return httpx.post(
        srv.url + "/api/studies",
        content=STUDY.format(name=name),
        headers={**headers, "content-type": "application/yaml"},
    )


def login(srv, username: str, password: str) -> httpx.Client:
    c = httpx.Client(base_url=srv.url)
    r = c.post("/api/auth/login", json={"username": username, "password": password})
    assert r.status_code == 200, r.text
    assert r.json() == {"ok": True, "username": username, "role": "researcher"}
    return c


def test_logins_survive_a_restart_and_researchers_see_only_their_studies(tmp_path):
    db = f"sqlite:///{tmp_path / 'c.db'}"
    engine = open_engine(db)
    users.add_user(engine, "alice", "alice's password")
    users.add_user(engine, "bob", "bob's password!")
    bob_token = users.new_api_token(engine, "bob")
    settings = Settings(port=0, database_url=db, data_dir=tmp_path, viser=False, admin_token=ADMIN)
    with ServerThread(settings) as srv:
        alice = login(srv, "alice", "alice's password")
        cookie = alice.cookies.get("coachlab_admin")
        r = httpx.post(
            srv.url + "/api/auth/login", json={"username": "alice", "password": "bob's password!"}
        )
        assert r.status_code == 401
        a = alice.post(
            "/api/studies",
            content=STUDY.format(name="alice-study"),
            headers={"content-type": "application/yaml"},
        )
        assert a.status_code == 201, a.text
        bob = {"Authorization": f"Bearer {bob_token}"}
        b = make_study(srv, "bob-study", bob)
        assert b.status_code == 201
        a_id, b_id = a.json()["id"], b.json()["id"]
        admin_token_study = make_study(srv, "admin-study", {"Authorization": f"Bearer {ADMIN}"})
        assert admin_token_study.status_code == 201
    with Session(engine) as s:  # only the cookie's hash is stored
        hashes = s.scalars(select(LoginSessionRow.token_hash)).all()
    assert cookie not in hashes and users.token_hash(cookie) in hashes

    with ServerThread(settings) as srv:  # a new process would see the same rows
        alice = httpx.Client(base_url=srv.url, cookies={"coachlab_admin": cookie})
        assert alice.get("/api/auth/status").json()["username"] == "alice"
        names = [s["name"] for s in alice.get("/api/studies").json()["studies"]]
        assert names == ["alice-study"]
        assert alice.get(f"/api/studies/{a_id}").status_code == 200
        mine_404 = alice.get(f"/api/studies/{b_id}")
        unknown_404 = alice.get("/api/studies/" + "0" * 32)
        assert mine_404.status_code == unknown_404.status_code == 404
        assert alice.post(f"/api/studies/{b_id}/participants", json={"n": 1}).status_code == 404
        bob = {"Authorization": f"Bearer {bob_token}"}
        listed = httpx.get(srv.url + "/api/studies", headers=bob).json()["studies"]
        assert [s["name"] for s in listed] == ["bob-study"]
        admin = {"Authorization": f"Bearer {ADMIN}"}
        listed = httpx.get(srv.url + "/api/studies", headers=admin).json()["studies"]
        assert {s["name"] for s in listed} == {"alice-study", "bob-study", "admin-study"}
        # Removing an account ends its logins and tokens at once.
        users.remove_user(engine, "alice")
        users.remove_user(engine, "bob")
        assert alice.get("/api/studies").status_code == 401
        assert httpx.get(srv.url + "/api/studies", headers=bob).status_code == 401
        # Logging out deletes the login row: the old cookie stops working.
        users.add_user(engine, "carol", "carol's password")
        carol = login(srv, "carol", "carol's password")
        old = carol.cookies.get("coachlab_admin")
        assert carol.post("/api/auth/logout").status_code == 200
        replay = httpx.get(srv.url + "/api/studies", cookies={"coachlab_admin": old})
        assert replay.status_code == 401


def test_user_command_adds_lists_tokens_and_removes(tmp_path):
    db = str(tmp_path / "cli.db")

    def user(*args: str, stdin: str = "") -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "coachlab.cli", "user", "--db", db, *args],
            input=stdin,
            capture_output=True,
            text=True,
            timeout=120,
        )

    added = user("add", "dana", "--role", "admin", "--password-stdin", stdin="dana's password\n")
    assert added.returncode == 0, added.stderr
    listed = user("list")
    assert "dana" in listed.stdout and "admin" in listed.stdout
    token = user("token", "dana").stdout.strip()
    engine = open_engine(db)
    assert users.token_account(engine, token).username == "dana"
    bad = user("add", "eve", "--password-stdin", stdin="short\n")
    assert bad.returncode == 2 and "password" in bad.stderr
    assert user("remove", "dana").returncode == 0
    assert users.token_account(engine, token) is None
    assert "no accounts" in user("list").stdout


def test_production_mode_serve_refuses_and_never_echoes_the_token(tmp_path):
    env_token = "weak"
    run = subprocess.run(
        [sys.executable, "-m", "coachlab.cli", "serve", "--data-dir", str(tmp_path)],
        env={"COACHLAB_ENV": "production", "COACHLAB_ADMIN_TOKEN": env_token, "PATH": ""},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 2 and "COACHLAB_ADMIN_TOKEN" in run.stderr
    assert env_token not in run.stderr.replace("COACHLAB_ADMIN_TOKEN", "")


def test_production_mode_sets_secure_cookies_and_hsts(tmp_path):
    settings = Settings(
        port=0,
        data_dir=tmp_path,
        viser=False,
        env="production",
        admin_token="p" * 32,
        public_url="https://study.example.org",
        allowed_hosts=["127.0.0.1"],
    )
    assert settings.free_sessions == "off"
    with ServerThread(settings) as srv:
        r = httpx.post(srv.url + "/api/auth/login", json={"token": "p" * 32})
        assert r.status_code == 200 and "secure" in r.headers["set-cookie"].lower()
        assert "max-age=31536000" in r.headers["strict-transport-security"]
        assert httpx.post(srv.url + "/api/sessions", json={}).status_code == 403


def test_researchers_see_only_their_own_experiments(tmp_path):
    db = f"sqlite:///{tmp_path / 'e.db'}"
    engine = open_engine(db)
    users.add_user(engine, "alice", "alice's password")
    users.add_user(engine, "bob", "bob's password!")
    alice = {"Authorization": f"Bearer {users.new_api_token(engine, 'alice')}"}
    bob = {"Authorization": f"Bearer {users.new_api_token(engine, 'bob')}"}
    admin = {"Authorization": f"Bearer {ADMIN}"}
    body = {"task": "cartpole", "agents": ["coach"], "runs": 1, "rollouts": 2}
    settings = Settings(port=0, database_url=db, data_dir=tmp_path, viser=False, admin_token=ADMIN)
    with ServerThread(settings) as srv:
        ids = {}
        for who, headers in (("alice", alice), ("bob", bob), ("admin", admin)):
            r = httpx.post(srv.url + "/api/experiments", json=body, headers=headers)
            assert r.status_code == 201, r.text
            ids[who] = r.json()["id"]

        def listed(headers: dict) -> set[str]:
            r = httpx.get(srv.url + "/api/experiments", headers=headers)
            return {e["id"] for e in r.json()}

        assert listed(alice) == {ids["alice"]} and listed(bob) == {ids["bob"]}
        assert listed(admin) == set(ids.values())
        for path in ("", "/curves", "/summary", "/plots"):
            r = httpx.get(f"{srv.url}/api/experiments/{ids['alice']}{path}", headers=bob)
            assert r.status_code == 404, (path, r.text)
        assert (
            httpx.delete(f"{srv.url}/api/experiments/{ids['alice']}", headers=bob).status_code
            == 404
        )
        r = httpx.get(f"{srv.url}/api/experiments/{ids['alice']}", headers=alice)
        assert r.status_code == 200 and r.json()["id"] == ids["alice"]
        assert (
            httpx.get(f"{srv.url}/api/experiments/{ids['bob']}", headers=admin).status_code == 200
        )
