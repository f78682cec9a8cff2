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
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from fastapi import APIRouter, HTTPException, Request, Response, WebSocket

from coachlab.sims.base import FloatArray, Scene
from coachlab.teaching.session import SessionConfig, build_task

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
    latest: FloatArray | None = None
    drawn: FloatArray | None = None
    sent: dict[tuple[str, str], tuple[float, ...]] = field(default_factory=dict)


class _Views:
    """The view process's side: the viser servers and the thread that updates them."""

    def __init__(self, rate_hz: float) -> None:
        self.period = 1.0 / rate_hz
        self.views: dict[str, _View] = {}
        self.lock = threading.Lock()
        self.stopping = threading.Event()
        self.n_updates = 0

    def open(self, session_id: str, config: SessionConfig) -> int:
        """Start a loopback viser server drawing the session's scene; returns its port."""
        import viser  # noqa: PLC0415 - heavy, only in the view process

        scene = build_task(config).scene()
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
        handles = _draw(server, scene)
        with self.lock:
            self.views[session_id] = _View(server, scene, handles)
        return int(server.get_port())

    def close(self, session_id: str) -> None:
        """Stop a session's viser server."""
        with self.lock:
            view = self.views.pop(session_id, None)
        if view is not None:
            try:
                view.server.stop()
            except Exception:  # noqa: BLE001
                log.exception("stopping viser for %s", session_id)

    def n_clients(self, session_id: str) -> int:
        """Browsers connected to a view (viser counts one from its first camera report)."""
        view = self.views.get(session_id)
        return 0 if view is None else len(view.server.get_clients())

    def take(self, states: dict[str, FloatArray]) -> None:
        """New latest states (a batch from the app)."""
        for session_id, state in states.items():
            view = self.views.get(session_id)
            if view is not None:
                view.latest = state

    def run(self) -> None:
        """Send each watched view its newest state, at most every ``period``."""
        next_t = time.monotonic()
        while not self.stopping.is_set():
            next_t += self.period
            delay = next_t - time.monotonic()
            if delay > 0:
                self.stopping.wait(delay)
            else:
                next_t = time.monotonic()
            with self.lock:
                views = list(self.views.items())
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
        """Send the bodies' new poses; only the values that changed since the last frame.

        Each value set is a viser message (encoded, queued to the server's loop, sent): the
        cart-pole's track never moves and its cart never turns, so skipping unchanged ones
        halves a frame's messages (6 -> 3).
        """
        poses = view.scene.poses(np.asarray(state))
        sent = view.sent
        with view.server.atomic():
            for name, (position, wxyz) in poses.items():
                handle = view.handles.get(name)
                if handle is None:
                    continue
                for attr, value in (("position", position), ("wxyz", wxyz)):
                    values = tuple(np.asarray(value, float).tolist())
                    if sent.get((name, attr)) != values:
                        setattr(handle, attr, np.asarray(values))
                        sent[(name, attr)] = values
        view.drawn = state
        self.n_updates += 1


def _draw(server: Any, scene: Scene) -> dict[str, Any]:
    try:  # keep the iframe uncluttered: the teach page has its own controls
        server.gui.configure_theme(control_width="small", show_logo=False, show_share_button=False)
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
            handles[body.name] = server.scene.add_box(name, color=body.color, dimensions=(x, y, z))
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


def _view_main(ctrl_fd: int, state_fd: int, rate_hz: float) -> None:
    """View process: answer the app's requests; take its state batches; update the views."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the app decides when to stop (pipe EOF)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    logging.basicConfig(level=logging.WARNING, format="coachlab-view: %(message)s")
    ctrl = Connection(ctrl_fd)
    states = Connection(state_fd, writable=False)
    views = _Views(rate_hz)

    def receive_states() -> None:
        with contextlib.suppress(EOFError, OSError):
            while True:
                views.take(states.recv())

    threading.Thread(target=receive_states, name="states", daemon=True).start()
    updater = threading.Thread(target=views.run, name="updater", daemon=True)
    updater.start()
    try:
        while True:
            try:
                request = ctrl.recv()
            except (EOFError, OSError):
                break
            kind, args = request[0], request[1:]
            try:
                if kind == "open":
                    answer: Any = views.open(*args)
                elif kind == "close":
                    answer = views.close(*args)
                elif kind == "clients":
                    answer = views.n_clients(*args)
                elif kind == "updates":
                    answer = views.n_updates
                else:
                    break  # "stop"
                ctrl.send(("ok", answer))
            except Exception as exc:  # noqa: BLE001 - report it; the process carries on
                ctrl.send(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        views.stopping.set()
        updater.join(2.0)
        for session_id in list(views.views):
            views.close(session_id)


class ViewHub:
    """The app's handle on the 3-D views, which live in a process of their own.

    viser's work (turning states into poses, encoding and sending its frames: ~0.4 ms of CPU per
    frame, measured by bench/live.py) would otherwise hold the GIL against the tick loop, so a
    child process (``python -m coachlab.server.view``) owns the viser servers and their updater,
    and the app only sends it, at most ``rate_hz`` times a second, one batch of the latest
    states of the sessions with a view. The app keeps what its routes need (each view's loopback
    port and whether it shows the developer panel) and relays the browsers' websockets.

    Args:
        enabled: Run 3-D views at all.
        max_views: Most views at once (further sessions draw the 2-D canvas).
        rate_hz: Most frames per second each watched view is sent.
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
        self.rate_hz = rate_hz
        self.period = 1.0 / rate_hz
        self.show_panel = show_panel
        self._ports: dict[str, int] = {}
        self._panels: dict[str, bool] = {}
        self._latest: dict[str, FloatArray] = {}
        self._lock = threading.Lock()  # one request at a time on the control pipe
        self._stop = threading.Event()
        self._proc: subprocess.Popen[bytes] | None = None
        self._ctrl: Connection | None = None
        self._states: Connection | None = None
        self._sender: threading.Thread | None = None
        self.error: str | None = None

    def start(self) -> None:
        """Start the view process and the thread that sends it the states."""
        if not self.enabled or self._proc is not None:
            return
        ctrl_parent, ctrl_child = socket.socketpair()
        state_r, state_w = os.pipe()
        cmd = [sys.executable, "-m", "coachlab.server.view", str(ctrl_child.fileno()),
               str(state_r), str(self.rate_hz)]  # fmt: skip
        try:
            # Not in asyncio debug mode (the test suite sets it): viser queues its messages
            # from the updater thread with call_soon, which debug mode refuses off the loop.
            env = {k: v for k, v in os.environ.items() if k != "PYTHONASYNCIODEBUG"}
            self._proc = subprocess.Popen(
                cmd, pass_fds=(ctrl_child.fileno(), state_r), stdin=subprocess.DEVNULL, env=env
            )
        except OSError as exc:
            self.error = f"cannot start the view process: {exc}"
            log.warning("%s; sessions draw the 2-D canvas", self.error)
            self.enabled = False
            return
        finally:
            ctrl_child.close()
            os.close(state_r)
        self._ctrl = Connection(ctrl_parent.detach())
        self._states = Connection(state_w, readable=False)
        self._sender = threading.Thread(target=self._send_states, name="coachlab-view", daemon=True)
        self._sender.start()

    def _request(self, *request: Any) -> Any:
        """Ask the view process; its answer (raises RuntimeError for its errors)."""
        if self._ctrl is None:
            raise RuntimeError(self.error or "the view process is not running")
        with self._lock:
            try:
                self._ctrl.send(request)
                status, answer = self._ctrl.recv()
            except (EOFError, OSError) as exc:
                self.error = f"the view process is gone: {exc}"
                raise RuntimeError(self.error) from exc
        if status != "ok":
            raise RuntimeError(answer)
        return answer

    def open(
        self, session_id: str, config: SessionConfig, *, show_panel: bool | None = None
    ) -> bool:
        """Start a session's view (blocking: call it off the event loop).

        Args:
            session_id: The session.
            config: The session's configuration (its task's scene is drawn; a scene itself
                cannot cross to the view process: its pose function is a closure).
            show_panel: Show viser's developer panel (None: the hub's default).

        Returns:
            Whether the session has a view (False: disabled, full, or viser failed).
        """
        if not self.enabled or self._proc is None:
            return False
        if session_id in self._ports:
            return True
        if len(self._ports) >= self.max_views:
            return False
        try:
            port = int(self._request("open", session_id, config))
        except RuntimeError as exc:  # the view is optional: never break the app
            self.error = str(exc)
            log.warning("3-D view unavailable for session %s: %s", session_id, exc)
            return False
        self._panels[session_id] = self.show_panel if show_panel is None else show_panel
        self._ports[session_id] = port
        return True

    def has_view(self, session_id: str) -> bool:
        """Whether the session has a 3-D view."""
        return session_id in self._ports

    def port(self, session_id: str) -> int | None:
        """The session's internal (loopback) viser port, or None."""
        return self._ports.get(session_id)

    def shows_panel(self, session_id: str) -> bool:
        """Whether the session's view shows viser's developer panel."""
        return self._panels.get(session_id, False)

    def n_clients(self, session_id: str) -> int:
        """Browsers connected to the session's view (asks the view process)."""
        return int(self._request("clients", session_id)) if session_id in self._ports else 0

    @property
    def n_updates(self) -> int:
        """Frames the view process has sent to watched views so far."""
        return int(self._request("updates")) if self._proc is not None else 0

    def push(self, session_id: str, state: FloatArray) -> None:
        """Hand over a session's latest state (a dict assignment; safe from any thread)."""
        if session_id in self._ports:
            self._latest[session_id] = state

    def close(self, session_id: str) -> None:
        """Stop a session's view."""
        if self._ports.pop(session_id, None) is None:
            return
        self._panels.pop(session_id, None)
        self._latest.pop(session_id, None)
        with contextlib.suppress(RuntimeError):
            self._request("close", session_id)

    def stop(self) -> None:
        """Stop the sender thread and the view process (which stops every viser server)."""
        self._stop.set()
        if self._sender is not None:
            self._sender.join(2.0)
        for session_id in list(self._ports):
            self.close(session_id)
        if self._proc is not None:
            with contextlib.suppress(RuntimeError):
                self._request("stop")
            for conn in (self._ctrl, self._states):
                if conn is not None:
                    conn.close()
            try:
                self._proc.wait(5)
            except subprocess.TimeoutExpired:
                self._proc.kill()
            self._proc = None

    def _send_states(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            next_t += self.period
            delay = next_t - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_t = time.monotonic()
            if not self._latest or self._states is None:
                continue
            batch, self._latest = self._latest, {}
            try:
                self._states.send(batch)
            except OSError as exc:
                self.error = f"the view process is gone: {exc}"
                log.warning("%s; 3-D views stop updating", self.error)
                return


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


if __name__ == "__main__":
    _view_main(int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3]))
