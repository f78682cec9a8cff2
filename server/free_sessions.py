"""Free sessions (outside a study): who may open them, how many, and the slots kept for studies.

``Settings.free_sessions`` says who may (see there); by default ("local") clients on this
machine may, so ``make run`` works, and anyone else needs a researcher's credential. Free
sessions may take at most ``max_sessions - reserved_study_sessions`` live slots in total (the
rest are kept for study participants), one client address at most
``max_free_sessions_per_client`` of them (researchers and local clients are exempt), and each
closes after ``free_idle_timeout`` seconds without a viewer (its page resumes it from the log
on reconnect).
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import HTTPException
from starlette.requests import HTTPConnection

from coachlab.server.auth import auth_of
from coachlab.server.security import client_key, is_local_client
from coachlab.server.settings import Settings


class FreeSessions:
    """The free-session policy of one app (state: which client opened which live session)."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self._by_client: dict[str, set[str]] = {}
        self._pending: dict[str, int] = {}

    @property
    def limit(self) -> int:
        """Most live sessions (of any kind) at which a free one may still start."""
        return max(0, self.settings.max_sessions - self.settings.reserved_study_sessions)

    async def may_create(self, conn: HTTPConnection) -> bool:
        """Whether ``conn`` may open free sessions at all; True for researchers (no cap).

        Raises:
            HTTPException: 403 free sessions off; 401 a researcher credential is needed.
        """
        mode = self.settings.free_sessions
        if mode == "off":
            raise HTTPException(403, "free sessions are disabled on this server")
        if mode == "on" or (mode == "local" and is_local_client(conn)):
            account = await auth_of(conn).maybe_account(conn)
            return account is not None
        await auth_of(conn).require(conn)
        return True

    def check_capacity(self, manager: Any, n_pending: int = 0) -> None:
        """Raise 503 when free sessions have used their share of the live slots.

        Raises:
            HTTPException: 503.
        """
        if not self.settings.reserved_study_sessions:
            return  # no slots kept: the manager's own capacity check says when it is full
        if len(manager.sessions) + n_pending >= self.limit:
            raise HTTPException(
                503,
                f"no free session slot left ({self.limit} of {self.settings.max_sessions} "
                "live sessions; the rest are kept for study participants); try again later",
                headers={"Retry-After": "60"},
            )

    @asynccontextmanager
    async def slot(self, conn: HTTPConnection, manager: Any) -> AsyncIterator[list[str]]:
        """Hold a slot while a free session is made; append its id to the yielded list.

        Researchers and local clients are not held to the per-client cap (the slots kept for
        studies hold for everyone).

        Raises:
            HTTPException: 401/403 (see :meth:`may_create`), 429 this client holds its
                ``max_free_sessions_per_client``, 503 no slot left.
        """
        is_exempt = await self.may_create(conn) or is_local_client(conn)
        key = client_key(conn)
        pending = sum(self._pending.values())
        self.check_capacity(manager, pending)
        mine = self._by_client.setdefault(key, set())
        mine -= {sid for sid in mine if manager.get(sid) is None}  # in place: shared by calls
        if not is_exempt and len(mine) + self._pending.get(key, 0) >= (
            self.settings.max_free_sessions_per_client
        ):
            raise HTTPException(
                429,
                f"this address already has {len(mine)} live session(s) (at most "
                f"{self.settings.max_free_sessions_per_client}); close one or wait "
                f"{self.settings.free_idle_timeout:.0f} s after leaving it",
            )
        self._pending[key] = self._pending.get(key, 0) + 1
        made: list[str] = []
        try:
            yield made
        finally:
            self._pending[key] -= 1
            if not self._pending[key]:
                del self._pending[key]
            mine.update(made)
            if not mine and key not in self._pending:
                self._by_client.pop(key, None)  # forget addresses with nothing live
