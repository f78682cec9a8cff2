"""Researcher accounts: users with argon2id password hashes, login sessions, API tokens.

Secrets are never stored: passwords as argon2id hashes (argon2-cffi's defaults, RFC 9106's
second recommended option), login cookies and API tokens as sha256 (they are random, so no salt
is needed). Times are wall-clock seconds since the epoch.
"""

from __future__ import annotations

import hashlib
import re
import secrets
import time
from dataclasses import dataclass

from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError, VerifyMismatchError
from sqlalchemy import Engine, delete, select
from sqlalchemy.orm import Session

from coachlab.storage.experiments import ExperimentOwnerRow
from coachlab.storage.models import ApiTokenRow, LoginSessionRow, StudyOwnerRow, UserRow

ROLES = ("admin", "researcher")
#: Login names: letters, digits and ``._-``, 1..64 characters.
USERNAME = re.compile(r"^[A-Za-z0-9._-]{1,64}$")
#: Shortest password accepted [characters] (NIST SP 800-63B asks for at least 8).
MIN_PASSWORD = 10
#: Longest password accepted [characters] (argon2 hashes any length; this bounds the work).
MAX_PASSWORD = 1024

_hasher = PasswordHasher()
#: A hash of a random password, verified against when the user does not exist (same time).
_DUMMY_HASH = _hasher.hash(secrets.token_urlsafe(16))


class UserError(ValueError):
    """A user cannot be made or found as asked (the message says why)."""


@dataclass(frozen=True)
class Account:
    """Who a credential belongs to.

    Attributes:
        user_id: The account's id, or None for the bootstrap admin token.
        username: The login name ("admin-token" for the bootstrap token).
        role: admin or researcher.
    """

    user_id: str | None
    username: str
    role: str

    @property
    def is_admin(self) -> bool:
        """Whether the account may see and manage everything."""
        return self.role == "admin"


def token_hash(token: str) -> str:
    """sha256 hex of a random token."""
    return hashlib.sha256(token.encode()).hexdigest()


def _account(row: UserRow) -> Account:
    return Account(row.id, row.username, row.role)


def add_user(engine: Engine, username: str, password: str, role: str = "researcher") -> Account:
    """Create an account.

    Raises:
        UserError: A bad name, role or password, or the name is taken.
    """
    if not USERNAME.match(username):
        raise UserError("username: 1-64 letters, digits, '.', '_' or '-'")
    if role not in ROLES:
        raise UserError(f"role: one of {', '.join(ROLES)}")
    if not MIN_PASSWORD <= len(password) <= MAX_PASSWORD:
        raise UserError(f"password: {MIN_PASSWORD} to {MAX_PASSWORD} characters")
    with Session(engine) as db:
        if db.scalar(select(UserRow).where(UserRow.username == username)) is not None:
            raise UserError(f"user {username!r} exists")
        row = UserRow(
            id=secrets.token_hex(16),
            username=username,
            password_hash=_hasher.hash(password),
            role=role,
            created_at=time.time(),
        )
        db.add(row)
        db.commit()
        return _account(row)


def list_users(engine: Engine) -> list[tuple[Account, float, int]]:
    """Every account with its creation time and number of API tokens, by name."""
    with Session(engine) as db:
        rows = db.scalars(select(UserRow).order_by(UserRow.username)).all()
        tokens = db.scalars(select(ApiTokenRow.user_id)).all()
        return [(_account(r), r.created_at, tokens.count(r.id)) for r in rows]


def remove_user(engine: Engine, username: str) -> None:
    """Delete an account with its logins, tokens and ownerships.

    Its studies and experiments stay, seen by admins only.

    Raises:
        UserError: No such user.
    """
    with Session(engine) as db:
        row = db.scalar(select(UserRow).where(UserRow.username == username))
        if row is None:
            raise UserError(f"no user {username!r}")
        for table in (LoginSessionRow, ApiTokenRow, StudyOwnerRow, ExperimentOwnerRow):
            db.execute(delete(table).where(table.user_id == row.id))
        db.delete(row)
        db.commit()


def verify_password(engine: Engine, username: str, password: str) -> Account | None:
    """The account if the password is right (None otherwise, in about the same time)."""
    if len(password) > MAX_PASSWORD:
        return None
    with Session(engine) as db:
        row = db.scalar(select(UserRow).where(UserRow.username == username))
        stored = row.password_hash if row is not None else _DUMMY_HASH
        try:
            _hasher.verify(stored, password)
        except (VerifyMismatchError, VerificationError, InvalidHashError):
            return None
        if row is None:
            return None
        if _hasher.check_needs_rehash(stored):
            row.password_hash = _hasher.hash(password)
            db.commit()
        return _account(row)


def new_login(engine: Engine, account: Account, lifetime: float) -> str:
    """A new login cookie value for ``account``, valid ``lifetime`` seconds."""
    cookie = secrets.token_urlsafe(32)
    now = time.time()
    with Session(engine) as db:
        db.execute(delete(LoginSessionRow).where(LoginSessionRow.expires_at < now))
        db.add(
            LoginSessionRow(
                token_hash=token_hash(cookie),
                user_id=account.user_id,
                role=account.role,
                created_at=now,
                expires_at=now + lifetime,
            )
        )
        db.commit()
    return cookie


def login_account(engine: Engine, cookie: str) -> Account | None:
    """The account of an unexpired login cookie."""
    with Session(engine) as db:
        row = db.get(LoginSessionRow, token_hash(cookie))
        if row is None or row.expires_at <= time.time():
            return None
        if row.user_id is None:
            return Account(None, "admin-token", row.role)
        user = db.get(UserRow, row.user_id)
        return _account(user) if user is not None else None


def end_login(engine: Engine, cookie: str) -> None:
    """Forget a login cookie."""
    with Session(engine) as db:
        db.execute(delete(LoginSessionRow).where(LoginSessionRow.token_hash == token_hash(cookie)))
        db.commit()


def new_api_token(engine: Engine, username: str, name: str = "script") -> str:
    """A new API token for ``username`` (shown once; only its hash is kept).

    Raises:
        UserError: No such user.
    """
    token = "cl_" + secrets.token_urlsafe(32)
    with Session(engine) as db:
        row = db.scalar(select(UserRow).where(UserRow.username == username))
        if row is None:
            raise UserError(f"no user {username!r}")
        db.add(
            ApiTokenRow(
                token_hash=token_hash(token), user_id=row.id, name=name[:64], created_at=time.time()
            )
        )
        db.commit()
    return token


def token_account(engine: Engine, token: str) -> Account | None:
    """The account an API token belongs to."""
    with Session(engine) as db:
        row = db.get(ApiTokenRow, token_hash(token))
        if row is None:
            return None
        user = db.get(UserRow, row.user_id)
        return _account(user) if user is not None else None


#: What a researcher can own: a study or an experiment, each with its table and id column.
OwnedKind = type[StudyOwnerRow] | type[ExperimentOwnerRow]
OWNED: dict[str, tuple[OwnedKind, str]] = {
    "study": (StudyOwnerRow, "study_id"),
    "experiment": (ExperimentOwnerRow, "experiment_id"),
}


def set_owner(engine: Engine, kind: str, object_id: str, account: Account) -> None:
    """Record that ``account`` made the ``kind`` (study, experiment) ``object_id``.

    Nothing for the bootstrap admin token (what it makes, admins see).
    """
    if account.user_id is None:
        return
    table, column = OWNED[kind]
    with Session(engine) as db:
        db.merge(table(**{column: object_id, "user_id": account.user_id}))
        db.commit()


def owner(engine: Engine, kind: str, object_id: str) -> str | None:
    """The user id that owns a study or experiment (None: made with the admin token)."""
    table, column = OWNED[kind]
    with Session(engine) as db:
        return db.scalar(select(table.user_id).where(getattr(table, column) == object_id))


def owned(engine: Engine, kind: str, user_id: str) -> set[str]:
    """Ids of the studies or experiments ``user_id`` owns."""
    table, column = OWNED[kind]
    with Session(engine) as db:
        return set(db.scalars(select(getattr(table, column)).where(table.user_id == user_id)))
