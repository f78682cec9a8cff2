"""The 3-D view: a loopback viser server per live session, reached only through the app.

viser (imported lazily: it costs ~0.2 s) runs its own thread and event loop on its own port and
cannot be mounted inside FastAPI. Each session's viser server therefore listens on an ephemeral
port of 127.0.0.1 only, and the app forwards to it (one origin: no port but the app's is ever
exposed, so a reverse proxy with one HTTPS address serves everything):

- ``GET {root}/view/{session}/`` is viser's client page (the very file viser itself would serve,
  read once from its package), with a style sheet that hides viser's developer panel ("Connected
  ws://...", Save Canvas, Reset View, Dev Settings, the scene tree) and its notifications unless
  the session shows it (:attr:`ViewHub.show_panel`);
- the websocket ``{root}/view/{session}`` (the client connects to its page's URL) is relayed
  frame by frame to the session's viser server, with viser's subprotocol.

The realtime loop only hands each session's latest state to :meth:`ViewHub.push` (a dict
assignment); a separate updater thread turns states into poses and sends them to viser at up to
``rate_hz``, and only for sessions someone is watching, so the view never costs the tick loop
more than that assignment plus the relay of the frames. Any failure (viser missing, a crash
while drawing) disables the view for that session and the page falls back to its 2-D canvas; it
never breaks the app.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import gzip
import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from fastapi import APIRouter, HTTPException, Request, Response, WebSocket

from coachlab.sims.base import FloatArray, Scene

if TYPE_CHECKING:
    from fastapi import FastAPI

log = logging.getLogger(__name__)

#: Hides viser's control panel (the only panel holding checkboxes: Orbit Origin Tool, Dev
#: Settings) and its notifications; checked in Chromium by tests/e2e/test_proxy_caddy.py.
HIDE_PANEL_CSS = (
    "<style>.mantine-Paper-root:has(.mantine-Checkbox-root),"
    ".mantine-Notifications-root{display:none!important}</style>"
)
#: Close code when a view's session or viser server is gone (4404 like the teach socket's).
CLOSE_NO_VIEW = 4404


@dataclass
class _View:
    server: Any
    scene: Scene
    handles: dict[str, Any]
    port: int
    show_panel: bool
    latest: FloatArray | None = None
    drawn: FloatArray | None = None
    lock: threading.Lock = field(default_factory=threading.Lock)


class ViewHub:
    """Owns the viser servers of the live sessions and the thread that updates them.

    Args:
        enabled: Run 3-D views at all.
        max_views: Most views at once (further sessions draw the 2-D canvas).
        rate_hz: Most pose updates per second sent to each watched view.
        show_panel: Default for :meth:`open`'s ``show_panel``.
    """

    def __init__(
        self,
        *,
        enabled: bool = True,
        max_views: int = 64,
        rate_hz: float = 50.0,
        show_panel: bool = False,
    ) -> None:
        self.enabled = enabled
        self.max_views = max_views
        self.period = 1.0 / rate_hz
        self.show_panel = show_panel
        self._views: dict[str, _View] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: str | None = None
        self.n_updates = 0

    def start(self) -> None:
        """Start the updater thread (viser itself starts per session, on demand)."""
        if not self.enabled or self._thread is not None:
            return
        self._thread = threading.Thread(target=self._run, name="coachlab-view", daemon=True)
        self._thread.start()

    def open(self, session_id: str, scene: Scene, *, show_panel: bool | None = None) -> bool:
        """Start a loopback viser server for a session and draw its scene.

        Blocking (viser binds a port and starts a thread): call it off the event loop.

        Args:
            session_id: The session.
            scene: What to draw.
            show_panel: Show viser's developer panel (None: the hub's default).

        Returns:
            Whether the session has a view.
        """
        if not self.enabled:
            return False
        with self._lock:
            if session_id in self._views:
                return True
            if len(self._views) >= self.max_views:
                return False
        try:
            import viser  # noqa: PLC0415 - heavy, optional at runtime

            server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
            port = int(server.get_port())
            handles = self._draw(server, scene)
        except Exception as exc:  # noqa: BLE001 - the view is optional: never break the app
            self.error = f"{type(exc).__name__}: {exc}"
            log.warning("3-D view unavailable for session %s: %s", session_id, self.error)
            return False
        panel = self.show_panel if show_panel is None else show_panel
        with self._lock:
            self._views[session_id] = _View(server, scene, handles, port, panel)
        return True

    @staticmethod
    def _draw(server: Any, scene: Scene) -> dict[str, Any]:
        try:  # keep the iframe uncluttered: the teach page has its own controls
            server.gui.configure_theme(
                control_width="small", show_logo=False, show_share_button=False
            )
        except (AttributeError, TypeError, ValueError):
            log.debug("this viser version cannot configure its theme")
        server.scene.set_up_direction("+z")
        server.initial_camera.position = scene.camera_position
        server.initial_camera.look_at = scene.camera_look_at
        server.scene.add_grid("/ground", width=10.0, height=10.0, position=(0.0, 0.0, -0.001))
        handles: dict[str, Any] = {}
        for body in scene.bodies:
            name = "/bodies" + body.name.replace("/", "_")  # world poses: no parenting
            if body.shape == "box":
                x, y, z = body.size
                handles[body.name] = server.scene.add_box(
                    name, color=body.color, dimensions=(x, y, z)
                )
            elif body.shape == "cylinder":
                radius, height = body.size[0], body.size[1]
                handles[body.name] = server.scene.add_cylinder(
                    name, radius=radius, height=height, color=body.color
                )
            else:
                handles[body.name] = server.scene.add_icosphere(
                    name, radius=body.size[0], color=body.color
                )
        return handles

    def has_view(self, session_id: str) -> bool:
        """Whether the session has a 3-D view."""
        return session_id in self._views

    def port(self, session_id: str) -> int | None:
        """The session's internal (loopback) viser port, or None."""
        view = self._views.get(session_id)
        return None if view is None else view.port

    def shows_panel(self, session_id: str) -> bool:
        """Whether the session's view shows viser's developer panel."""
        view = self._views.get(session_id)
        return view is not None and view.show_panel

    def n_clients(self, session_id: str) -> int:
        """Browsers connected to the session's view."""
        view = self._views.get(session_id)
        return 0 if view is None else len(view.server.get_clients())

    def push(self, session_id: str, state: FloatArray) -> None:
        """Hand over a session's latest state (cheap; safe from any thread)."""
        view = self._views.get(session_id)
        if view is not None:
            view.latest = state

    def close(self, session_id: str) -> None:
        """Stop a session's viser server."""
        with self._lock:
            view = self._views.pop(session_id, None)
        if view is not None:
            try:
                view.server.stop()
            except Exception:  # noqa: BLE001
                log.exception("stopping viser for %s", session_id)

    def stop(self) -> None:
        """Stop the updater thread and every viser server."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        for session_id in list(self._views):
            self.close(session_id)

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            next_t += self.period
            delay = next_t - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_t = time.monotonic()
            with self._lock:
                views = list(self._views.items())
            for session_id, view in views:
                state = view.latest
                if state is None or state is view.drawn:
                    continue
                try:
                    if not view.server.get_clients():
                        continue
                    self._update(view, state)
                except Exception:  # noqa: BLE001 - drop this session's view, keep the rest
                    log.exception("3-D view update failed for %s; closing it", session_id)
                    self.close(session_id)

    def _update(self, view: _View, state: FloatArray) -> None:
        poses = view.scene.poses(np.asarray(state))
        with view.server.atomic():
            for name, (position, wxyz) in poses.items():
                handle = view.handles.get(name)
                if handle is not None:
                    handle.position = np.asarray(position, float)
                    handle.wxyz = np.asarray(wxyz, float)
        view.drawn = state
        self.n_updates += 1


# --------------------------------------------------------------------------- forwarding


@functools.cache
def _client_page(hide_panel: bool) -> tuple[bytes, bytes]:
    """The viser client page (plain, gzip), with the style sheet hiding its panel if asked."""
    import viser  # noqa: PLC0415

    html = (Path(viser.__file__).parent / "client" / "build" / "index.html").read_bytes()
    if hide_panel:
        html = html.replace(b"</head>", HIDE_PANEL_CSS.encode() + b"</head>", 1)
    return html, gzip.compress(html, 6)


def install_view_routes(app: FastAPI) -> None:
    """Add the view's page and websocket relay (reached under the app's root path).

    Access goes through the app's session guard (``app.state.session_guard``, set by the
    studies), exactly like the teach page's websocket.
    """
    router = APIRouter()

    async def may_see(conn: Request | WebSocket, session_id: str) -> bool:
        guard = getattr(app.state, "session_guard", None)
        return True if guard is None else bool(await guard(conn, session_id))

    @router.get("/view/{session_id}/", include_in_schema=False)
    async def view_page(session_id: str, request: Request) -> Response:
        hub: ViewHub = app.state.view
        if not hub.has_view(session_id) or not await may_see(request, session_id):
            raise HTTPException(404, "no 3-D view for this session")
        plain, packed = _client_page(not hub.shows_panel(session_id))
        headers = {"Cache-Control": "no-cache", "Vary": "Accept-Encoding"}
        if "gzip" in request.headers.get("accept-encoding", ""):
            headers["Content-Encoding"] = "gzip"
            return Response(packed, media_type="text/html", headers=headers)
        return Response(plain, media_type="text/html", headers=headers)

    @router.websocket("/view/{session_id}")
    async def view_socket(ws: WebSocket, session_id: str) -> None:
        hub: ViewHub = app.state.view
        port = hub.port(session_id)
        protocols = [p for p in ws.scope.get("subprotocols", []) if p.startswith("viser-v")]
        if port is None or not protocols or not await may_see(ws, session_id):
            await ws.accept()
            await ws.close(CLOSE_NO_VIEW, "no 3-D view for this session")
            return
        await relay(ws, f"ws://127.0.0.1:{port}", protocols[0])

    app.include_router(router)


async def relay(ws: WebSocket, upstream_url: str, subprotocol: str) -> None:
    """Pass frames both ways between a browser's websocket and a loopback viser server."""
    from websockets.asyncio.client import connect  # noqa: PLC0415
    from websockets.exceptions import ConnectionClosed, InvalidHandshake  # noqa: PLC0415

    try:
        upstream = await connect(
            upstream_url,
            subprotocols=[subprotocol],  # type: ignore[list-item]
            compression=None,
            max_size=None,
            open_timeout=5,
        )
    except (OSError, InvalidHandshake, TimeoutError):
        await ws.accept()
        await ws.close(CLOSE_NO_VIEW, "the 3-D view is not running")
        return
    await ws.accept(subprotocol=subprotocol)

    async def down() -> None:  # viser -> browser (scene updates, binary msgpack)
        async for message in upstream:
            if isinstance(message, bytes):
                await ws.send_bytes(message)
            else:
                await ws.send_text(message)

    async def up() -> None:  # browser -> viser (camera, clicks)
        while True:
            message = await ws.receive()
            if message["type"] == "websocket.disconnect":
                return
            data = message.get("bytes")
            await upstream.send(data if data is not None else message.get("text", ""))

    tasks = [asyncio.ensure_future(down()), asyncio.ensure_future(up())]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError, ConnectionClosed, Exception):
                await task
        await upstream.close()
        with contextlib.suppress(Exception):
            await ws.close()
