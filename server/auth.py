"""Who is asking: the researcher (admin token, login cookie) or a participant (invite token).

Only hashes are kept: the admin token's sha256 (from the settings, or a random token generated
and logged once when none is configured), the sha256 of each login cookie, and the participants'
token hashes in the database. The researcher authenticates with ``Authorization: Bearer <token>``
(or ``X-Admin-Token``) or with the cookie the login page sets; participants with their invite
link, which sets an HTTP-only cookie, or the ``X-Participant-Token`` header.
"""

from __future__ import annotations

import logging
import secrets
import time

from fastapi import HTTPException
from starlette.requests import HTTPConnection

from coachlab.storage.studies import hash_token

log = logging.getLogger(__name__)

ADMIN_COOKIE = "coachlab_admin"
PARTICIPANT_COOKIE = "coachlab_participant"
PARTICIPANT_HEADER = "x-participant-token"
#: How long a researcher login lasts [s].
LOGIN_LIFETIME = 12 * 3600.0


def bearer(conn: HTTPConnection) -> str | None:
    """The admin token a request presents in its headers (Bearer or X-Admin-Token)."""
    auth = conn.headers.get("authorization", "")
    if auth.lower().startswith("bearer "):
        return auth[7:].strip()
    return conn.headers.get("x-admin-token")


def participant_token(conn: HTTPConnection) -> str | None:
    """The participant token a request or websocket presents (header, then cookie)."""
    return conn.headers.get(PARTICIPANT_HEADER) or conn.cookies.get(PARTICIPANT_COOKIE)


class AdminAuth:
    """Checks researcher credentials (see the module docstring).

    Attributes:
        generated_token: The token generated at start-up when none was configured (else None).
    """

    def __init__(self, token: str | None) -> None:
        self.generated_token: str | None = None
        if not token:
            token = secrets.token_urlsafe(24)
            self.generated_token = token
            log.warning(
                "no COACHLAB_ADMIN_TOKEN set; the study admin token for this run is %s", token
            )
        self._hash = hash_token(token)
        self._logins: dict[str, float] = {}

    def is_token(self, token: str | None) -> bool:
        """Whether ``token`` is the admin token (constant-time on the hashes)."""
        if not token or len(token) > 256:
            return False
        return secrets.compare_digest(hash_token(token), self._hash)

    def login(self, token: str) -> str | None:
        """A new login cookie value for the right token, else None."""
        if not self.is_token(token):
            return None
        now = time.time()
        self._logins = {h: t for h, t in self._logins.items() if t > now}
        cookie = secrets.token_urlsafe(32)
        self._logins[hash_token(cookie)] = now + LOGIN_LIFETIME
        return cookie

    def logout(self, cookie: str | None) -> None:
        """Forget a login cookie."""
        if cookie:
            self._logins.pop(hash_token(cookie), None)

    def _is_login(self, cookie: str | None) -> bool:
        if not cookie or len(cookie) > 256:
            return False
        expires = self._logins.get(hash_token(cookie))
        return expires is not None and expires > time.time()

    def is_admin(self, conn: HTTPConnection) -> bool:
        """Whether the request carries valid researcher credentials."""
        token = bearer(conn)
        if token is not None:
            return self.is_token(token)
        return self._is_login(conn.cookies.get(ADMIN_COOKIE))

    def require(self, conn: HTTPConnection) -> None:
        """Raise unless the request is the researcher's.

        Raises:
            HTTPException: 401 without (valid) researcher credentials; 403 when the request only
                carries a participant's token (participants cannot manage studies).
        """
        if self.is_admin(conn):
            return
        if bearer(conn) is None and conn.cookies.get(ADMIN_COOKIE) is None:
            if participant_token(conn):
                raise HTTPException(403, "participant links cannot manage studies")
            raise HTTPException(
                401,
                "researcher login required (log in at /admin/login or send "
                "Authorization: Bearer <admin token>)",
                headers={"WWW-Authenticate": "Bearer"},
            )
        raise HTTPException(
            401, "invalid or expired admin credentials", headers={"WWW-Authenticate": "Bearer"}
        )
