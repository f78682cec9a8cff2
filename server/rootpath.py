"""Serving under a path prefix (``Settings.root_path``, e.g. ``/coachlab`` behind a proxy).

:class:`RootPathPages` puts the prefix in each request's ASGI ``root_path``: Starlette then
strips it from the path when the proxy passes it on (a proxy that strips it works as well), and
``url_for`` adds it to the links it makes. The pages,
though, name their style sheets, scripts and links from the host's root (``href="/static/..."``),
so :class:`RootPathPages` also rewrites the HTML pages the app sends: every root-relative ``href``,
``src`` and ``action`` gets the prefix, and ``window.COACHLAB_ROOT`` (the prefix) is defined
for the scripts, which build their URLs from it (``COACHLAB_ROOT + '/api/...'``).
"""

from __future__ import annotations

import json
import re

from starlette.types import ASGIApp, Message, Receive, Scope, Send

_ATTRIBUTE = re.compile(rb'((?:href|src|action)=")/(?!/)')


def normalize_root(root: str) -> str:
    """``coachlab/`` -> ``/coachlab``; empty stays empty.

    Raises:
        ValueError: For a prefix with characters a URL path segment cannot hold unescaped.
    """
    root = "/" + root.strip("/") if root.strip("/") else ""
    if not re.fullmatch(r"(/[A-Za-z0-9._~-]+)*", root):
        raise ValueError(f"root_path must be a plain URL path like /coachlab, got {root!r}")
    return root


def rewrite_page(html: bytes, root: str) -> bytes:
    """Prefix the root-relative links of a page and define ``window.COACHLAB_ROOT``."""
    prefix = root.encode()
    html = _ATTRIBUTE.sub(rb"\1" + prefix + b"/", html)
    script = f"<script>window.COACHLAB_ROOT={json.dumps(root)};</script>".encode()
    if b"<head>" in html:
        return html.replace(b"<head>", b"<head>" + script, 1)
    return script + html


class RootPathPages:
    """ASGI middleware: :func:`rewrite_page` on every uncompressed ``text/html`` response."""

    def __init__(self, app: ASGIApp, root: str) -> None:
        self.app = app
        self.root = root

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Set the scope's root path; buffer and rewrite HTML answers."""
        if scope["type"] not in ("http", "websocket") or not self.root:
            await self.app(scope, receive, send)
            return
        if not scope.get("root_path"):  # Starlette strips it from the path if present
            scope = {**scope, "root_path": self.root}
        if scope["type"] == "websocket":
            await self.app(scope, receive, send)
            return
        start: Message | None = None
        chunks: list[bytes] = []

        async def capture(message: Message) -> None:
            nonlocal start
            if message["type"] == "http.response.start":
                headers = dict(message.get("headers", []))
                is_html = headers.get(b"content-type", b"").startswith(b"text/html")
                if is_html and b"content-encoding" not in headers:
                    start = message
                    return
                await send(message)
                return
            if start is None or message["type"] != "http.response.body":
                await send(message)
                return
            chunks.append(message.get("body", b""))
            if message.get("more_body", False):
                return
            body = rewrite_page(b"".join(chunks), self.root)
            headers = [(k, v) for k, v in start.get("headers", []) if k != b"content-length"]
            headers.append((b"content-length", str(len(body)).encode()))
            await send({**start, "headers": headers})
            await send({"type": "http.response.body", "body": body})

        await self.app(scope, receive, capture)
