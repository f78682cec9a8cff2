"""Who is asking: a researcher or a participant -- every endpoint's access check is here.

A researcher presents an account's login cookie, an API token or the bootstrap admin token; a
participant an invite token.

Researchers authenticate with ``Authorization: Bearer <token>`` (or ``X-Admin-Token``), where the
token is the bootstrap admin token (``COACHLAB_ADMIN_TOKEN``) or a per-user API token
(``coachlab user token``), or with the login cookie ``POST /api/auth/login`` sets after a
username and password (or the admin token). Credentials are only ever read from headers and
cookies, never from the URL. A header credential, when present, decides alone (a wrong one is a
401 even next to a valid cookie). Logins are rows of ``login_sessions`` (they survive a
restart). Participants present their invite token as the cookie ``/p/<token>`` sets or the
``X-Participant-Token`` header.

Failed credentials are throttled per client address and kind (login, bearer, participant) by
:class:`~coachlab.server.security.AuthThrottle`: 429 once over the limit, even for the right one.

Roles: admin sees and manages everything; researcher only the studies they made (anyone else's
look exactly like unknown ids).
"""

from __future__ import annotations

import asyncio
import logging
import os
import re
import secrets
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, FastAPI, HTTPException, Request, Security
from fastapi.responses import JSONResponse
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel, ConfigDict, Field
from starlette.requests import HTTPConnection

from coachlab.server.security import AuthThrottle, client_key
from coachlab.server.settings import Settings
from coachlab.storage import studies as st
from coachlab.storage import users
from coachlab.storage.models import ParticipantRow
from coachlab.storage.users import Account

log = logging.getLogger(__name__)

ADMIN_COOKIE = "coachlab_admin"
PARTICIPANT_COOKIE = "coachlab_participant"
PARTICIPANT_HEADER = "x-participant-token"
#: How long a researcher login lasts [s].
LOGIN_LIFETIME = 12 * 3600.0
#: Longest credential looked at [characters]; longer ones are wrong without a lookup.
MAX_CREDENTIAL = 256
#: The account the bootstrap admin token stands for.
ADMIN_TOKEN_ACCOUNT = Account(None, "admin-token", "admin")
#: File in the data folder the generated admin token is written to (mode 0600), never logged.
GENERATED_TOKEN_FILE = "admin-token"
_TOKEN_CHARS = re.compile(r"[A-Za-z0-9_\-]{1,128}")


class ErrorOut(BaseModel):
    """An error (the HTTP status code says which)."""

    detail: str


#: OpenAPI responses of every endpoint behind :func:`researcher`.
AUTH_ERRORS: dict[int | str, dict[str, Any]] = {
    401: {"model": ErrorOut, "description": "Missing, wrong or expired researcher credentials."},
    403: {"model": ErrorOut, "description": "Credentials without the needed role."},
    429: {"model": ErrorOut, "description": "Too many failed credentials from this client."},
}


def bearer(conn: HTTPConnection) -> str | None:
    """The researcher token a request presents in its headers (Bearer or X-Admin-Token).

    None when it presents none; "" (wrong) for another Authorization scheme, or when both
    headers are sent and disagree.
    """
    auth = conn.headers.get("authorization")
    key = conn.headers.get("x-admin-token")
    if auth is None:
        return key
    scheme, _, value = auth.partition(" ")
    token = value.strip() if scheme.lower() == "bearer" else ""
    if key is not None and not secrets.compare_digest(key.encode(), token.encode()):
        return ""
    return token


def is_token_shaped(token: str) -> bool:
    """Whether ``token`` could be an invite token (``secrets.token_urlsafe`` characters)."""
    return _TOKEN_CHARS.fullmatch(token) is not None


def participant_token(conn: HTTPConnection) -> str | None:
    """The participant token a request or websocket presents (header, then cookie)."""
    return conn.headers.get(PARTICIPANT_HEADER) or conn.cookies.get(PARTICIPANT_COOKIE)


def _unauthorized(message: str) -> HTTPException:
    return HTTPException(401, message, headers={"WWW-Authenticate": "Bearer"})


class AdminAuth:
    """Checks researcher and participant credentials (see the module docstring).

    Attributes:
        generated_token: The token generated at start-up when none was configured (else None).
        throttle: Failed-credential limits per client.
    """

    def __init__(self, app: FastAPI, settings: Settings) -> None:
        self.app = app
        self.settings = settings
        token = settings.admin_token
        self.generated_token: str | None = None
        if not token:
            token = secrets.token_urlsafe(24)
            self.generated_token = token
            where = _write_generated(settings.data_dir, token)
            log.warning("no COACHLAB_ADMIN_TOKEN set; this run's admin token is in %s", where)
        self._hash = users.token_hash(token)
        self.throttle = AuthThrottle(settings.auth_failures_per_minute)

    @property
    def engine(self) -> Any:
        """The database engine (opened by the app's lifespan)."""
        return self.app.state.engine

    def is_token(self, token: str | None) -> bool:
        """Whether ``token`` is the bootstrap admin token (constant-time on the hashes)."""
        if not token or len(token) > MAX_CREDENTIAL:
            return False
        return secrets.compare_digest(users.token_hash(token), self._hash)

    # ------------------------------------------------------------------ researchers

    async def _header_account(self, conn: HTTPConnection, token: str) -> Account | None:
        if self.is_token(token):
            return ADMIN_TOKEN_ACCOUNT
        if not token or len(token) > MAX_CREDENTIAL:
            return None
        return await asyncio.to_thread(users.token_account, self.engine, token)

    async def account(self, conn: HTTPConnection) -> Account | None:
        """The researcher a request or websocket authenticates as (None: not a researcher).

        A wrong credential counts against the client's throttle.

        Raises:
            HTTPException: 429 while the client is over its failed-credential limit.
        """
        token = bearer(conn)
        if token is not None:
            self.throttle.check(conn, "bearer")
            found = await self._header_account(conn, token)
            if found is None:
                self.throttle.failed(conn, "bearer", token)
            return found
        cookie = conn.cookies.get(ADMIN_COOKIE)
        if not cookie:
            return None
        if len(cookie) > MAX_CREDENTIAL:
            return None
        self.throttle.check(conn, "login")
        found = await asyncio.to_thread(users.login_account, self.engine, cookie)
        if found is None:
            self.throttle.failed(conn, "login", cookie)
        return found

    async def maybe_account(self, conn: HTTPConnection) -> Account | None:
        """:meth:`account`, but None instead of 429 (for pages and websockets)."""
        try:
            return await self.account(conn)
        except HTTPException:
            return None

    async def require(self, conn: HTTPConnection, *, admin: bool = False) -> Account:
        """The researcher (an admin if ``admin``) the request comes from.

        Raises:
            HTTPException: 401 without or with wrong researcher credentials (403 when it only
                carries a participant's token), 403 a researcher where an admin is needed,
                429 too many failed credentials.
        """
        found = await self.account(conn)
        if found is None:
            if bearer(conn) is None and conn.cookies.get(ADMIN_COOKIE) is None:
                if participant_token(conn):
                    raise HTTPException(403, "participant links cannot manage studies")
                raise _unauthorized(
                    "researcher login required (log in at /admin/login or send "
                    "Authorization: Bearer <token>)"
                )
            raise _unauthorized("invalid or expired researcher credentials")
        if admin and not found.is_admin:
            raise HTTPException(403, "this needs an admin account")
        return found

    async def may_manage(self, account: Account, object_id: str, kind: str = "study") -> bool:
        """Whether ``account`` may see and manage the study (or experiment) ``object_id``.

        Admins see everything; a researcher what their own account made.
        """
        if account.is_admin:
            return True
        owner = await asyncio.to_thread(users.owner, self.engine, kind, object_id)
        return owner is not None and owner == account.user_id

    # ------------------------------------------------------------------ participants

    async def participant_by_token(
        self, conn: HTTPConnection, token: str, *, now: float | None = None
    ) -> ParticipantRow:
        """The participant of an invite token, counting wrong ones against the throttle.

        Raises:
            HTTPException: 429 over the limit; 404 unknown, 410 expired (from the study store).
        """
        self.throttle.check(conn, "participant")
        try:
            return await asyncio.to_thread(st.participant_by_token, self.engine, token, now=now)
        except st.StudyError as exc:
            if exc.status == 404:
                self.throttle.failed(conn, "participant", token)
            raise HTTPException(exc.status, str(exc)) from None


def _write_generated(data_dir: Path, token: str) -> Path:
    """Write the generated admin token to ``<data_dir>/admin-token`` (owner-only)."""
    path = Path(data_dir) / GENERATED_TOKEN_FILE
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(token + "\n")
    except OSError as exc:
        log.warning("cannot write the generated admin token to %s: %s", path, exc)
    return path


# --------------------------------------------------------------------------- dependencies

_api_key = APIKeyHeader(
    name="X-Admin-Token", auto_error=False, description="The admin token or an API token."
)
_bearer = HTTPBearer(
    auto_error=False, description="The admin token or a researcher's API token (Bearer)."
)


def auth_of(conn: HTTPConnection) -> AdminAuth:
    """The app's :class:`AdminAuth`."""
    found: AdminAuth = conn.app.state.auth
    return found


async def researcher(
    request: Request,
    _key: Annotated[str | None, Security(_api_key)] = None,
    _bearer_: Annotated[HTTPAuthorizationCredentials | None, Security(_bearer)] = None,
) -> Account:
    """Dependency: the request is a researcher's (any role); see :meth:`AdminAuth.require`."""
    return await auth_of(request).require(request)


async def may_reach_session(
    conn: HTTPConnection, session_id: str, participants: bool = True
) -> bool:
    """Ask the access hook (``app.state.session_guard``, set by the studies) about a session.

    Args:
        conn: The request or websocket.
        session_id: The session asked for.
        participants: Whether the participant who runs a study session may reach it (the teach
            websocket) or only its researchers (the session REST: it names the condition).
    """
    guard = getattr(conn.app.state, "session_guard", None)
    return True if guard is None else bool(await guard(conn, session_id, participants))


async def session_access(request: Request, session_id: str) -> None:
    """Dependency: 404 for a session the caller may not reach (the same answer as unknown).

    A study session's REST is its researchers' only: it shows the agent and its configuration,
    which a blinded participant must not learn.

    Raises:
        HTTPException: 404.
    """
    if not await may_reach_session(request, session_id, participants=False):
        raise HTTPException(404, f"no session {session_id!r}")


# --------------------------------------------------------------------------- login router


class PasswordLogin(BaseModel):
    """Body of ``POST /api/auth/login`` for an account."""

    model_config = ConfigDict(extra="forbid")

    username: str = Field(max_length=64)
    password: str = Field(max_length=users.MAX_PASSWORD)


class TokenLogin(BaseModel):
    """Body of ``POST /api/auth/login`` with the bootstrap admin token."""

    model_config = ConfigDict(extra="forbid")

    token: str = Field(max_length=MAX_CREDENTIAL)


class LoginOut(BaseModel):
    """Answer of ``POST /api/auth/login``."""

    ok: bool
    username: str
    role: str


class AuthStatus(BaseModel):
    """Answer of ``GET /api/auth/status``."""

    is_admin: bool
    """Whether the caller is logged in as a researcher (any role; kept for the pages)."""
    username: str | None
    role: str | None


def build_auth_router() -> APIRouter:
    """``/api/auth/login``, ``/logout`` and ``/status``."""
    router = APIRouter(prefix="/api/auth", tags=["auth"])

    @router.post(
        "/login",
        response_model=LoginOut,
        responses={
            401: {"model": ErrorOut, "description": "Wrong username, password or token."},
            429: AUTH_ERRORS[429],
        },
    )
    async def login(body: PasswordLogin | TokenLogin, request: Request) -> JSONResponse:
        """Log in; sets the HTTP-only login cookie (survives a server restart)."""
        auth = auth_of(request)
        auth.throttle.check(request, "login")
        if isinstance(body, TokenLogin):
            account = ADMIN_TOKEN_ACCOUNT if auth.is_token(body.token) else None
        else:
            auth.throttle.check(request, "login-user", key=body.username)
            account = await asyncio.to_thread(
                users.verify_password, auth.engine, body.username, body.password
            )
            if account is None:
                auth.throttle.failed(request, "login-user", body.password, key=body.username)
        if account is None:
            attempt = body.token if isinstance(body, TokenLogin) else body.password
            auth.throttle.failed(request, "login", f"{getattr(body, 'username', '')}\0{attempt}")
            log.info("failed login from %s", client_key(request))
            raise HTTPException(401, "wrong username, password or token")
        cookie = await asyncio.to_thread(users.new_login, auth.engine, account, LOGIN_LIFETIME)
        response = JSONResponse(
            LoginOut(ok=True, username=account.username, role=account.role).model_dump()
        )
        response.set_cookie(
            ADMIN_COOKIE,
            cookie,
            httponly=True,
            samesite="strict",
            secure=auth.settings.is_production or request.url.scheme == "https",
            max_age=int(LOGIN_LIFETIME),
        )
        return response

    @router.post("/logout")
    async def logout(request: Request) -> dict[str, bool]:
        """End this browser's login (the cookie stops working everywhere)."""
        cookie = request.cookies.get(ADMIN_COOKIE)
        if cookie and len(cookie) <= MAX_CREDENTIAL:
            await asyncio.to_thread(users.end_login, auth_of(request).engine, cookie)
        response = JSONResponse({"ok": True})
        response.delete_cookie(ADMIN_COOKIE)
        return response  # type: ignore[return-value]

    @router.get("/status")
    async def status(request: Request) -> AuthStatus:
        """Who the caller is logged in as (never an error)."""
        account = await auth_of(request).maybe_account(request)
        return AuthStatus(
            is_admin=account is not None,
            username=account.username if account else None,
            role=account.role if account else None,
        )

    return router
