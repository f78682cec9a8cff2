"""Edge defences: client identity, trusted Host and Origin, headers, log redaction, throttle.

Who the client is, which Host and Origin to trust, the security headers, access-log redaction
and the throttle on failed credentials.

Everything here is applied once, by :func:`install_security` (middleware, log filter) or by
the one function the endpoints call (:func:`public_base`, :func:`origin_allowed`,
:class:`AuthThrottle`), so no endpoint builds links or checks origins on its own.
"""

from __future__ import annotations

import base64
import hashlib
import ipaddress
import logging
import re
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any
from urllib.parse import parse_qsl, urlencode, urlsplit

from fastapi import FastAPI, HTTPException
from limits import RateLimitItemPerMinute
from limits.storage import MemoryStorage
from limits.strategies import MovingWindowRateLimiter
from starlette.datastructures import Headers, MutableHeaders
from starlette.middleware.trustedhost import TrustedHostMiddleware
from starlette.requests import HTTPConnection
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from coachlab.server.settings import Settings

log = logging.getLogger(__name__)

#: Host names that always mean this machine.
LOOPBACK_NAMES = ("127.0.0.1", "localhost", "::1", "[::1]")
#: Request headers a reverse proxy adds; their presence means the client is not local.
FORWARDING_HEADERS = ("forwarded", "x-forwarded-for", "x-real-ip", "x-forwarded-host")
#: Query parameters whose values are secrets (compared case-insensitively, as substrings).
SECRET_PARAMS = ("token", "key", "secret", "password", "auth", "sig", "code", "session")
#: A path segment this long made of token characters is a capability or id [characters].
MIN_TOKEN_SEGMENT = 16
_TOKEN_SEGMENT = re.compile(rf"^[A-Za-z0-9_\-]{{{MIN_TOKEN_SEGMENT},}}$")
_INLINE_SCRIPT = re.compile(r"<script>(.*?)</script>", re.S)


# --------------------------------------------------------------------------- the client


def client_key(conn: HTTPConnection) -> str:
    """The client's address (after uvicorn applied trusted proxy headers), for limits."""
    return conn.client.host if conn.client is not None else "unknown"


def is_local_client(conn: HTTPConnection) -> bool:
    """Whether the request comes from this machine directly (loopback, not via a proxy)."""
    if any(h in conn.headers for h in FORWARDING_HEADERS):
        return False
    try:
        return ipaddress.ip_address(client_key(conn)).is_loopback
    except ValueError:
        return False


def app_path(scope: Scope) -> str:
    """The request path below the app's root path (Starlette may or may not include it)."""
    path, root = scope.get("path", "/"), scope.get("root_path", "")
    if root and path.startswith(root):
        path = path[len(root) :]
    return path or "/"


# --------------------------------------------------------------------------- host and origin


def _netloc(scheme: str, netloc: str) -> str:
    """``host[:port]`` lower-cased, without the scheme's default port."""
    netloc = netloc.lower()
    default = {"http": ":80", "ws": ":80", "https": ":443", "wss": ":443"}.get(scheme)
    if default and netloc.endswith(default):
        netloc = netloc[: -len(default)]
    return netloc


def allowed_hosts(settings: Settings) -> list[str]:
    """Host names accepted in the ``Host`` header (see ``Settings.allowed_hosts``)."""
    if settings.allowed_hosts is not None:
        return list(settings.allowed_hosts)
    if settings.host in ("0.0.0.0", "::", "") and not settings.public_url:
        # Listening everywhere with no public address: the names are unknown, accept any
        # (links still come from public_url once it is set; production requires it).
        return ["*"]
    hosts = [*LOOPBACK_NAMES, settings.host]
    if settings.public_url:
        hostname = urlsplit(settings.public_url).hostname
        if hostname:
            hosts.append(hostname)
    return sorted(set(hosts))


def public_base(conn: HTTPConnection) -> str:
    """The app's public address without a trailing slash, for links sent to people.

    ``Settings.public_url`` when set; otherwise the request's own base URL, whose Host the
    trusted-host middleware has already checked.
    """
    settings: Settings = conn.app.state.settings
    if settings.public_url:
        return settings.public_url.rstrip("/")
    return str(conn.base_url).rstrip("/")


def origin_allowed(conn: HTTPConnection) -> bool:
    """Whether a websocket's ``Origin`` is the app's own (or a configured extra origin).

    Browsers always send ``Origin`` on websockets, so a page on another site (or another port
    of this one) riding on the participant's cookie is refused; clients that are not browsers
    send none and carry no ambient cookie, so they are let through.
    """
    origin = conn.headers.get("origin")
    if origin is None:
        return True
    settings: Settings = conn.app.state.settings
    parts = urlsplit(origin)
    if not parts.scheme or not parts.netloc:
        return False
    given = _netloc(parts.scheme, parts.netloc)
    scheme = {"ws": "http", "wss": "https"}.get(conn.url.scheme, conn.url.scheme)
    own = {_netloc(scheme, conn.headers.get("host", ""))}
    for extra in [settings.public_url or "", *settings.allowed_origins]:
        p = urlsplit(extra)
        if p.scheme and p.netloc:
            own.add(_netloc(p.scheme, p.netloc))
    return given in own


# --------------------------------------------------------------------------- headers


def _script_hashes(web_dir: Path) -> list[str]:
    """CSP sources ``'sha256-...'`` of every inline ``<script>`` of the pages."""
    out = []
    for page in sorted(web_dir.glob("*.html")):
        for body in _INLINE_SCRIPT.findall(page.read_text()):
            digest = base64.b64encode(hashlib.sha256(body.encode()).digest()).decode()
            out.append(f"'sha256-{digest}'")
    return sorted(set(out))


def content_security_policy(script_hashes: Iterable[str], frame_sources: Iterable[str]) -> str:
    """The pages' CSP: own origin only, inline scripts by hash, framed only by own pages."""
    return "; ".join(
        [
            "default-src 'self'",
            "script-src " + " ".join(["'self'", *script_hashes]),
            "style-src 'self'",
            "img-src 'self' data: blob:",
            "connect-src 'self'",
            "frame-src " + " ".join(["'self'", *frame_sources]),
            "frame-ancestors 'self'",
            "base-uri 'self'",
            "form-action 'self'",
            "object-src 'none'",
        ]
    )


#: Paths of FastAPI's interactive API pages, which load Swagger UI / ReDoc from a CDN and start
#: them with an inline script (FastAPI's defaults): they get :data:`DOCS_CSP` instead.
DOCS_PATHS = ("/docs", "/docs/oauth2-redirect", "/redoc")
DOCS_CSP = "; ".join(
    [
        "default-src 'self'",
        "script-src 'self' 'unsafe-inline' https://cdn.jsdelivr.net",
        "style-src 'self' 'unsafe-inline' https://cdn.jsdelivr.net https://fonts.googleapis.com",
        "font-src 'self' https://fonts.gstatic.com",
        "img-src 'self' data: https://fastapi.tiangolo.com https://cdn.redoc.ly",
        "worker-src 'self' blob:",
        "connect-src 'self'",
        "frame-ancestors 'self'",
        "object-src 'none'",
    ]
)


class SecurityHeaders:
    """ASGI middleware adding the security headers to every HTTP response.

    ``X-Content-Type-Options: nosniff``, ``X-Frame-Options: SAMEORIGIN`` (the teach page frames
    the 3-D view of the same origin), ``Referrer-Policy``, the CSP of
    :func:`content_security_policy` and, in production, HSTS. Headers an endpoint set itself
    (e.g. ``Referrer-Policy: no-referrer`` on invite links) are kept.
    """

    def __init__(self, app: ASGIApp, settings: Settings, web_dir: Path) -> None:
        self.app = app
        self.settings = settings
        self.hashes = _script_hashes(web_dir)

    def _frame_sources(self, scope: Scope) -> list[str]:
        if not self.settings.viser:
            return []
        # The viser servers listen on their own ports of the same host (until they are served
        # through the app itself): allow exactly that host on any port.
        host = Headers(scope=scope).get("host", "").rsplit(":", 1)[0] or "127.0.0.1"
        return [f"http://{host}:*", f"https://{host}:*"]

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Pass the request on, adding the headers to its response."""
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        if app_path(scope) in DOCS_PATHS:
            csp = DOCS_CSP  # they show no user data and take no secret but the one typed in
        else:
            csp = content_security_policy(self.hashes, self._frame_sources(scope))

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = MutableHeaders(scope=message)
                headers.setdefault("X-Content-Type-Options", "nosniff")
                headers.setdefault("X-Frame-Options", "SAMEORIGIN")
                headers.setdefault("Referrer-Policy", "same-origin")
                headers.setdefault("Content-Security-Policy", csp)
                if self.settings.is_production:
                    headers.setdefault(
                        "Strict-Transport-Security", "max-age=31536000; includeSubDomains"
                    )
            await send(message)

        await self.app(scope, receive, send_with_headers)


# --------------------------------------------------------------------------- log redaction


def fingerprint(secret: str) -> str:
    """A short, non-reversible stand-in for a secret in logs (same secret, same stand-in)."""
    return "~" + hashlib.sha256(secret.encode()).hexdigest()[:8]


def redact_url(target: str) -> str:
    """A request target with its secrets replaced by fingerprints.

    Invite tokens (``/p/<token>``), session and other ids (path segments of at least
    ``MIN_TOKEN_SEGMENT`` token characters) and the values of query parameters named like
    secrets (``SECRET_PARAMS``) or looking like tokens are replaced.
    """
    path, sep, query = target.partition("?")
    segments = path.split("/")
    for i, seg in enumerate(segments):
        after_p = i > 0 and segments[i - 1] == "p" and seg
        if after_p or _TOKEN_SEGMENT.match(seg):
            segments[i] = fingerprint(seg)
    out = "/".join(segments)
    if sep:
        pairs = []
        for k, v in parse_qsl(query, keep_blank_values=True):
            secret = any(s in k.lower() for s in SECRET_PARAMS) or _TOKEN_SEGMENT.match(v)
            pairs.append((k, fingerprint(v) if secret and v else v))
        out += "?" + urlencode(pairs, safe="~")
    return out


class RedactingFilter(logging.Filter):
    """Rewrites request targets in uvicorn's log lines with :func:`redact_url`.

    The access log (``client - "GET <target> HTTP/1.1" 200``) and the websocket lines of the
    error log (``client - "WebSocket <target>" [accepted]``) carry the target as an argument
    that starts with "/".
    """

    def filter(self, record: logging.LogRecord) -> bool:
        """Redact in place; never drops a record."""
        args: Any = record.args
        if isinstance(args, tuple) and any(isinstance(a, str) and a[:1] == "/" for a in args):
            record.args = tuple(
                redact_url(a) if isinstance(a, str) and a[:1] == "/" else a for a in args
            )
        return True


def install_log_redaction() -> None:
    """Attach :class:`RedactingFilter` to uvicorn's access and error loggers (once)."""
    for name in ("uvicorn.access", "uvicorn.error"):
        logger = logging.getLogger(name)
        if not any(isinstance(f, RedactingFilter) for f in logger.filters):
            logger.addFilter(RedactingFilter())


# --------------------------------------------------------------------------- throttle


class AuthThrottle:
    """Failed credentials per client address and kind, in a one-minute moving window (limits).

    Call :meth:`check` before looking a credential up and :meth:`failed` when it was wrong; a
    client over the limit gets 429 for every credential of that kind until the window moves on,
    even the right one. Only *distinct* wrong credentials count: guessing needs new ones, while
    a page that keeps polling with a withdrawn link (many participants share one lab address)
    must not lock everyone out.
    """

    #: Length of the window [s] (the item below is per minute).
    WINDOW = 60.0
    #: Most remembered wrong credentials (older ones are forgotten first).
    MAX_REMEMBERED = 100_000

    def __init__(self, per_minute: int) -> None:
        self._limiter = MovingWindowRateLimiter(MemoryStorage())
        self._item = RateLimitItemPerMinute(per_minute)
        self._recent: dict[str, float] = {}

    def is_blocked(self, conn: HTTPConnection, kind: str, key: str | None = None) -> bool:
        """Whether this client (or ``key``, e.g. a user name, from anywhere) is over the limit."""
        return not self._limiter.test(self._item, kind, key or client_key(conn))

    def check(self, conn: HTTPConnection, kind: str, key: str | None = None) -> None:
        """Raise 429 while this client (or ``key``) is over the limit for ``kind``.

        Raises:
            HTTPException: 429 with ``Retry-After``.
        """
        if self.is_blocked(conn, kind, key):
            raise HTTPException(
                429,
                f"too many failed attempts ({kind}); wait a minute and try again",
                headers={"Retry-After": "60"},
            )

    def failed(
        self, conn: HTTPConnection, kind: str, credential: str, key: str | None = None
    ) -> None:
        """Count a wrong ``credential`` of ``kind`` by this client (or against ``key``).

        The same wrong credential again within the window is not counted again.
        """
        who = key or client_key(conn)
        seen = hashlib.sha256(f"{kind}\0{who}\0{credential}".encode()).hexdigest()
        now = time.monotonic()
        if now - self._recent.get(seen, -self.WINDOW) < self.WINDOW:
            return
        if len(self._recent) >= self.MAX_REMEMBERED:
            cutoff = now - self.WINDOW
            self._recent = {k: t for k, t in self._recent.items() if t > cutoff}
            while len(self._recent) >= self.MAX_REMEMBERED:
                self._recent.pop(next(iter(self._recent)))
        self._recent[seen] = now
        self._limiter.hit(self._item, kind, who)


def install_security(app: FastAPI, settings: Settings, web_dir: Path) -> None:
    """Add the trusted-host check, the security headers and access-log redaction to ``app``."""
    app.add_middleware(SecurityHeaders, settings=settings, web_dir=web_dir)
    hosts = allowed_hosts(settings)
    if hosts != ["*"]:
        app.add_middleware(TrustedHostMiddleware, allowed_hosts=hosts)
    else:
        log.warning(
            "listening on %s without COACHLAB_PUBLIC_URL or COACHLAB_ALLOWED_HOSTS: any Host "
            "header is accepted and links are built from it",
            settings.host,
        )
    install_log_redaction()
