"""The 3-D view: one loopback viser server for every live session, reached only through the app.

viser (imported lazily: it costs ~0.2 s) runs its own thread and event loop on its own port and
cannot be mounted inside FastAPI. One viser server, in a child *view process*, therefore listens
on an ephemeral port of 127.0.0.1 only, and the app forwards to it (one origin: no port but the
app's is ever exposed, so a reverse proxy with one HTTPS address serves everything):

- ``GET {root}/view/{session}/`` is viser's client page (the very file viser itself would serve,
  read once from its package), with a style sheet that hides viser's developer panel ("Connected
  ws://...", Save Canvas, Reset View, Dev Settings, the scene tree) and its notifications unless
  the session shows it (:attr:`ViewHub.show_panel`);
- the websocket ``{root}/view/{session}`` (the client connects to its page's URL) is relayed
  frame by frame to the viser server, with viser's subprotocol. viser does not know which page a
  client came from, so the relay connects one client at a time and the view process claims each
  new client for its session (:meth:`ViewHub.connect`); the client gets that session's bodies in
  its own client-scoped scene (``ClientHandle.scene``), so it never sees another session's.

The realtime loop only hands each session's latest state to :meth:`ViewHub.push` (a dict
assignment); a sender thread passes them to the view process at most ``rate_hz`` times a second,
which turns them into poses and sends them to the clients watching, so the view never costs the
tick loop more than that assignment plus the relay of the frames. Any failure (viser missing, a
crash while drawing) disables the view for that session and the page falls back to its 2-D
canvas; it never breaks the app.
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
from collections.abc import Callable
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
#: A state batch's views are drawn in this many groups, GROUP_GAP [s] apart (within the
#: shortest frame period, 1/60 s: settings.view_rate_hz <= 60).
N_GROUPS = 5
GROUP_GAP = 0.002


@dataclass
class _Watcher:
    """One browser's view of a session: its client-scoped bodies and what it was last sent."""

    client: Any
    handles: dict[str, Any]
    sent: dict[tuple[str, str], tuple[float, ...]] = field(default_factory=dict)


@dataclass
class _View:
    scene: Scene
    latest: FloatArray | None = None
    drawn: FloatArray | None = None
    watchers: dict[int, _Watcher] = field(default_factory=dict)


class _Views:
    """The view process's side: ONE viser server, a scene per connected client.

    Every session's browsers connect to the same loopback viser server (through the app's
    relay); each client is claimed for its session when it connects (:meth:`expect`, then
    :meth:`claimed`: the relay connects one client at a time) and gets that session's bodies
    in its own client-scoped scene, so a client only ever receives its own session's poses.
    The pose updates run on viser's own event loop (one thread for every view: a viser server
    per session was a thread and an event loop each, and their GIL hand-offs cost more than the
    frames, measured by bench/live.py).
    """

    def __init__(self) -> None:
        import viser  # noqa: PLC0415 - heavy, only in the view process

        self.views: dict[str, _View] = {}
        self.lock = threading.Lock()
        self.n_updates = 0
        self._pending: str | None = None  # the session the next connecting client is for
        self._claimed = threading.Condition(self.lock)
        self._claims: dict[str, int] = {}  # session -> client id claimed since expect()
        self._session_of: dict[int, str] = {}
        self.server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
        _configure(self.server)
        self.server.on_client_connect(self._connected)
        self.server.on_client_disconnect(self._disconnected)
        self.loop: asyncio.AbstractEventLoop = self.server.get_event_loop()

    @property
    def port(self) -> int:
        """The viser server's loopback port."""
        return int(self.server.get_port())

    def open(self, session_id: str, config: SessionConfig) -> int:
        """Take a session: its browsers get its task's scene; returns the server's port."""
        scene = build_task(config).scene()
        with self.lock:
            self.views[session_id] = _View(scene)
        return self.port

    def close(self, session_id: str) -> None:
        """Forget a session (the app closes its browsers' relayed websockets)."""
        with self.lock:
            view = self.views.pop(session_id, None)
        if view is not None:
            for watcher in list(view.watchers.values()):
                self._session_of.pop(watcher.client.client_id, None)

    def expect(self, session_id: str) -> None:
        """The next client to connect belongs to ``session_id`` (the relay connects it now)."""
        with self.lock:
            if session_id not in self.views:
                raise KeyError(f"no view for session {session_id}")
            self._pending = session_id
            self._claims.pop(session_id, None)

    def claimed(self, session_id: str, timeout: float = 5.0) -> int:
        """Wait until the client :meth:`expect` announced has connected; its client id.

        Raises:
            TimeoutError: No client connected in time (the claim is withdrawn).
        """
        with self._claimed:
            if not self._claimed.wait_for(lambda: session_id in self._claims, timeout):
                if self._pending == session_id:
                    self._pending = None
                raise TimeoutError(f"no viser client connected for session {session_id}")
            return self._claims.pop(session_id)

    async def _connected(self, client: Any) -> None:
        """Give a new client its session's scene (viser's connect callback, on its loop)."""
        with self.lock:
            session_id, self._pending = self._pending, None
            view = self.views.get(session_id) if session_id is not None else None
        if session_id is None or view is None:
            log.warning("a viser client connected without a session; it sees an empty scene")
            return
        try:
            client.camera.position = view.scene.camera_position
            client.camera.look_at = view.scene.camera_look_at
            state = view.drawn if view.drawn is not None else view.latest
            poses = view.scene.poses(np.asarray(state)) if state is not None else {}
            watcher = _Watcher(client, _draw(client.scene, view.scene, poses))
        except Exception:  # noqa: BLE001 - this client sees an empty scene; the rest go on
            log.exception("drawing the 3-D view of %s failed", session_id)
            return
        with self._claimed:
            view.watchers[client.client_id] = watcher
            self._session_of[client.client_id] = session_id
            self._claims[session_id] = client.client_id
            self._claimed.notify_all()

    async def _disconnected(self, client: Any) -> None:
        with self.lock:
            session_id = self._session_of.pop(client.client_id, None)
            view = self.views.get(session_id) if session_id is not None else None
            if view is not None:
                view.watchers.pop(client.client_id, None)

    def n_clients(self, session_id: str) -> int:
        """Browsers connected to a session's view (claimed for it)."""
        view = self.views.get(session_id)
        return 0 if view is None else len(view.watchers)

    def take(self, states: dict[str, FloatArray]) -> None:
        """New latest states (a batch from the app): drawn at once, on viser's loop.

        The app sends at most ``rate_hz`` batches a second, so a batch's arrival is the frame
        clock (a timer of this process's own beat against the app's: measured, 46-48 of 50
        frames a second reached the clients, whose views skipped a period's state when it
        arrived just after their timer and missed the next).
        """
        for session_id, state in states.items():
            view = self.views.get(session_id)
            if view is not None:
                view.latest = state
        with contextlib.suppress(RuntimeError):  # the loop is closed: the process is stopping
            self.loop.call_soon_threadsafe(self._spread)

    def _spread(self) -> None:
        """Draw the batch's views in :data:`N_GROUPS` groups :data:`GROUP_GAP` apart.

        Each group's frames reach the app's relay together, and relaying them holds the app's
        event loop: spread, a tick waits behind one group's frames instead of all of them.
        """
        with self.lock:
            watched = [(sid, v) for sid, v in self.views.items() if v.watchers]
        for i in range(N_GROUPS):
            group = watched[i::N_GROUPS]
            if group:
                self.loop.call_later(i * GROUP_GAP, self.update, group)

    def update(self, views: list[tuple[str, _View]]) -> None:
        """One frame of ``views`` (one group of :meth:`_spread`): those whose state changed."""
        for session_id, view in views:
            state = view.latest
            if state is None or state is view.drawn:
                continue
            try:
                values = _pose_values(view.scene.poses(np.asarray(state)))
                for watcher in list(view.watchers.values()):
                    _send_poses(watcher, values)
            except Exception:  # noqa: BLE001 - drop this session's view, keep the rest
                log.exception("3-D view update failed for %s; closing it", session_id)
                self.close(session_id)
                continue
            view.drawn = state
            self.n_updates += 1

    def stop(self) -> None:
        """Stop the viser server."""
        try:
            self.server.stop()
        except Exception:  # noqa: BLE001
            log.exception("stopping viser")


#: A frame's pose values: ``(body, "position" | "wxyz") -> values`` (world frame) [m, -].
PoseValues = dict[tuple[str, str], tuple[float, ...]]


def _pose_values(poses: dict[str, tuple[FloatArray, FloatArray]]) -> PoseValues:
    """The bodies' poses as plain tuples, computed once per session and frame."""
    values: PoseValues = {}
    for name, (position, wxyz) in poses.items():
        values[(name, "position")] = tuple(np.asarray(position, float).tolist())
        values[(name, "wxyz")] = tuple(np.asarray(wxyz, float).tolist())
    return values


def _send_poses(watcher: _Watcher, values: PoseValues) -> None:
    """Send one client the bodies' new poses; only the values that changed since its last frame.

    Each value is one of viser's own pose messages (``SetPositionMessage``,
    ``SetOrientationMessage``), queued on the client's scene like its handles' setters do but
    without their per-value cast and ``np.allclose`` (measured: half the view process's CPU;
    this function already skips unchanged values), all in one websocket frame per client and
    period (:meth:`ClientHandle.atomic`, then :meth:`ClientHandle.flush`). The cart-pole's
    track never moves and its cart never turns, so skipping unchanged values halves a frame's
    messages (6 -> 3). A viser without the queue (another version) gets the public setters.
    """
    from viser import _messages  # noqa: PLC0415 - the view process has viser loaded

    sent = watcher.sent
    queue = getattr(watcher.client.scene, "_queue_scene_message", None)
    with watcher.client.atomic():
        for key, value in values.items():
            handle = watcher.handles.get(key[0])
            if handle is None or sent.get(key) == value:
                continue
            if queue is None:
                setattr(handle, key[1], np.asarray(value))
            elif key[1] == "position":
                queue(_messages.SetPositionMessage(handle.name, value))  # type: ignore[arg-type]
            else:
                queue(_messages.SetOrientationMessage(handle.name, value))  # type: ignore[arg-type]
            sent[key] = value
    # Out now: viser otherwise batches a client's messages for another 1/60 s after they arrive
    # (its window), so at 50 Hz two frames often fell into one window and the older was dropped
    # (measured: ~45 of 50 frames/s, the slowest client 36).
    watcher.client.flush()


def _configure(server: Any) -> None:
    """What every view shares: theme, up direction, the ground grid (broadcast to all)."""
    try:  # keep the iframe uncluttered: the teach page has its own controls
        server.gui.configure_theme(control_width="small", show_logo=False, show_share_button=False)
    except (AttributeError, TypeError, ValueError):
        log.debug("this viser version cannot configure its theme")
    server.scene.set_up_direction("+z")
    server.scene.add_grid("/ground", width=10.0, height=10.0, position=(0.0, 0.0, -0.001))


def _draw(
    scene_api: Any, scene: Scene, poses: dict[str, tuple[FloatArray, FloatArray]]
) -> dict[str, Any]:
    """Add ``scene``'s bodies to one client's scene (``ClientHandle.scene``), at ``poses``."""
    handles: dict[str, Any] = {}
    for body in scene.bodies:
        name = "/bodies" + body.name.replace("/", "_")  # world poses: no parenting
        position, wxyz = poses.get(body.name, ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)))
        pose = {
            "position": tuple(np.asarray(position, float)),
            "wxyz": tuple(np.asarray(wxyz, float)),
        }
        if body.shape == "box":
            x, y, z = body.size
            handles[body.name] = scene_api.add_box(
                name, color=body.color, dimensions=(x, y, z), **pose
            )
        elif body.shape == "cylinder":
            radius, height = body.size[0], body.size[1]
            handles[body.name] = scene_api.add_cylinder(
                name, radius=radius, height=height, color=body.color, **pose
            )
        else:
            handles[body.name] = scene_api.add_icosphere(
                name, radius=body.size[0], color=body.color, **pose
            )
    return handles


def _view_main(ctrl_fd: int, state_fd: int) -> None:
    """View process: answer the app's requests; take its state batches; update the views."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the app decides when to stop (pipe EOF)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    logging.basicConfig(level=logging.WARNING, format="coachlab-view: %(message)s")
    ctrl = Connection(ctrl_fd)
    states = Connection(state_fd, writable=False)
    views = _Views()

    def receive_states() -> None:
        with contextlib.suppress(EOFError, OSError):
            while True:
                views.take(states.recv())

    threading.Thread(target=receive_states, name="states", daemon=True).start()
    handlers: dict[str, Callable[..., Any]] = {
        "open": views.open,
        "close": views.close,
        "clients": views.n_clients,
        "expect": views.expect,
        "claimed": views.claimed,
        "port": lambda: views.port,
        "updates": lambda: views.n_updates,
    }
    try:
        while True:
            try:
                request = ctrl.recv()
            except (EOFError, OSError):
                break
            handler = handlers.get(request[0])
            if handler is None:
                break  # "stop"
            try:
                ctrl.send(("ok", handler(*request[1:])))
            except Exception as exc:  # noqa: BLE001 - report it; the process carries on
                ctrl.send(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        views.stop()


class ViewHub:
    """The app's handle on the 3-D views, which live in a process of their own.

    viser's work (turning states into poses, encoding and sending its frames) would otherwise
    hold the GIL against the tick loop, so a child process (``python -m coachlab.server.view``)
    owns the one viser server and its updater, and the app only sends it, at most ``rate_hz``
    times a second, one batch of the latest states of the sessions with a view. The app keeps
    what its routes need (the sessions with a view, whether each shows the developer panel,
    the server's loopback port), relays the browsers' websockets (:meth:`connect` claims each
    new one for its session) and closes a session's relays with the session.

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
        self._port: int | None = None
        self._panels: dict[str, bool] = {}  # the sessions with a view -> shows the panel
        self._relays: dict[str, set[asyncio.Event]] = {}  # set: the session closed
        self._loop: asyncio.AbstractEventLoop | None = None
        self._claim_lock: asyncio.Lock | None = None  # one relay connects (and claims) at a time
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
        cmd = [sys.executable, "-m", "coachlab.server.view", str(ctrl_child.fileno()), str(state_r)]
        try:
            # Not in asyncio debug mode (the test suite sets it): viser queues its messages
            # from other threads with call_soon, which debug mode refuses off the loop.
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
        if session_id in self._panels:
            return True
        if len(self._panels) >= self.max_views:
            return False
        try:
            self._port = int(self._request("open", session_id, config))
        except RuntimeError as exc:  # the view is optional: never break the app
            self.error = str(exc)
            log.warning("3-D view unavailable for session %s: %s", session_id, exc)
            return False
        self._panels[session_id] = self.show_panel if show_panel is None else show_panel
        return True

    def has_view(self, session_id: str) -> bool:
        """Whether the session has a 3-D view."""
        return session_id in self._panels

    def port(self, session_id: str) -> int | None:
        """The internal (loopback) viser port serving the session's view, or None."""
        return self._port if session_id in self._panels else None

    def shows_panel(self, session_id: str) -> bool:
        """Whether the session's view shows viser's developer panel."""
        return self._panels.get(session_id, False)

    def n_clients(self, session_id: str) -> int:
        """Browsers connected to the session's view (asks the view process)."""
        return int(self._request("clients", session_id)) if session_id in self._panels else 0

    @property
    def n_updates(self) -> int:
        """Frames the view process has sent to watched views so far."""
        return int(self._request("updates")) if self._proc is not None else 0

    async def connect(self, session_id: str, subprotocol: str) -> Any:
        """Open the upstream websocket of one browser's view of ``session_id`` (a relay's).

        The view process has one viser server for every session, so each new client is claimed
        for its session: under a lock (one connect at a time), the view process is told which
        session the next client is for, the relay connects and reports a camera (viser counts a
        client from its first camera report; the browser's own reports follow), and the view
        process confirms it drew that session's scene for the new client.

        Returns:
            The connection (``websockets`` client), or None (no view, or the process failed).
        """
        from websockets.asyncio.client import connect  # noqa: PLC0415
        from websockets.exceptions import InvalidHandshake  # noqa: PLC0415

        port = self.port(session_id)
        if port is None:
            return None
        if self._claim_lock is None:
            self._claim_lock = asyncio.Lock()
        async with self._claim_lock:
            try:
                await asyncio.to_thread(self._request, "expect", session_id)
                upstream = await connect(
                    f"ws://127.0.0.1:{port}",
                    subprotocols=[subprotocol],  # type: ignore[list-item]
                    compression=None,
                    max_size=None,
                    open_timeout=5,
                )
            except (RuntimeError, OSError, InvalidHandshake, TimeoutError) as exc:
                log.warning("3-D view of %s: cannot connect: %s", session_id, exc)
                return None
            try:
                await upstream.send(camera_message())
                await asyncio.to_thread(self._request, "claimed", session_id)
            except Exception as exc:  # noqa: BLE001 - the view is optional
                log.warning("3-D view of %s: the client was not claimed: %s", session_id, exc)
                await upstream.close()
                return None
        return upstream

    def add_relay(self, session_id: str) -> asyncio.Event:
        """Register a relay of ``session_id``; the event is set when the session closes."""
        self._loop = asyncio.get_running_loop()
        closed = asyncio.Event()
        self._relays.setdefault(session_id, set()).add(closed)
        return closed

    def remove_relay(self, session_id: str, closed: asyncio.Event) -> None:
        """Unregister a relay that ended."""
        relays = self._relays.get(session_id)
        if relays is not None:
            relays.discard(closed)
            if not relays:
                del self._relays[session_id]

    def push(self, session_id: str, state: FloatArray) -> None:
        """Hand over a session's latest state (a dict assignment; safe from any thread)."""
        if session_id in self._panels:
            self._latest[session_id] = state

    def close(self, session_id: str) -> None:
        """Stop a session's view and close its browsers' relayed websockets (any thread)."""
        if self._panels.pop(session_id, None) is None:
            return
        self._latest.pop(session_id, None)
        relays = self._relays.pop(session_id, set())
        if relays and self._loop is not None:
            for closed in relays:
                with contextlib.suppress(RuntimeError):  # the loop is closed: nothing to end
                    self._loop.call_soon_threadsafe(closed.set)
        with contextlib.suppress(RuntimeError):
            self._request("close", session_id)

    def stop(self) -> None:
        """Stop the sender thread and the view process (which stops the viser server)."""
        self._stop.set()
        if self._sender is not None:
            self._sender.join(2.0)
        for session_id in list(self._panels):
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


def camera_message() -> bytes:
    """A camera report as a browser's viser client sends it (viser counts a client from one)."""
    import msgspec.msgpack  # noqa: PLC0415 - viser's own wire format
    from viser._messages import ViewerCameraMessage  # noqa: PLC0415

    camera = ViewerCameraMessage(
        wxyz=(1.0, 0.0, 0.0, 0.0), position=(3.0, 0.0, 1.0), fov=1.0, near=0.01, far=100.0,
        image_height=480, image_width=640, look_at=(0.0, 0.0, 0.0), up_direction=(0.0, 0.0, 1.0),
    )  # fmt: skip
    return msgspec.msgpack.encode(camera.as_serializable_dict())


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
        protocols = [p for p in ws.scope.get("subprotocols", []) if p.startswith("viser-v")]
        upstream = None
        if hub.has_view(session_id) and protocols and await may_see(ws, session_id):
            upstream = await hub.connect(session_id, protocols[0])
        if upstream is None:
            await ws.accept()
            await ws.close(CLOSE_NO_VIEW, "no 3-D view for this session")
            return
        closed = hub.add_relay(session_id)
        try:
            await relay(ws, upstream, protocols[0], closed)
        finally:
            hub.remove_relay(session_id, closed)

    app.include_router(router)


async def relay(ws: WebSocket, upstream: Any, subprotocol: str, closed: asyncio.Event) -> None:
    """Pass frames both ways between a browser's websocket and its viser connection.

    Args:
        ws: The browser's websocket (not accepted yet).
        upstream: The open ``websockets`` connection to the view process's viser server.
        subprotocol: viser's subprotocol (accepted with the browser's socket).
        closed: Set when the session closes: both sockets are closed then.
    """
    from websockets.exceptions import ConnectionClosed  # noqa: PLC0415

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

    tasks = [asyncio.ensure_future(f) for f in (down(), up(), closed.wait())]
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
            if closed.is_set():
                await ws.close(CLOSE_NO_VIEW, "the session closed")
            else:
                await ws.close()


if __name__ == "__main__":
    _view_main(int(sys.argv[1]), int(sys.argv[2]))
