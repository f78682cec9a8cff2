"""The 3-D view: one viser server per live session, drawn from the task's :class:`Scene`.

viser (imported lazily: it costs ~0.2 s and ~150 MiB) runs its own thread and event loop on its
own port; it cannot be mounted inside FastAPI. The realtime loop only hands each session's latest
state to :meth:`ViewHub.push` (a dict assignment); a separate updater thread turns states into
poses and sends them to viser at up to 50 Hz, and only for sessions someone is watching, so the
view never costs the tick loop more than that assignment. Any failure (viser missing, no free
port, a crash while drawing) disables the view for that session and the page falls back to its
2-D canvas; it never breaks the app.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from coachlab.sims.base import FloatArray, Scene

log = logging.getLogger(__name__)


@dataclass
class _View:
    server: Any
    scene: Scene
    handles: dict[str, Any]
    port: int
    latest: FloatArray | None = None
    drawn: FloatArray | None = None
    lock: threading.Lock = field(default_factory=threading.Lock)


class ViewHub:
    """Owns the viser servers of the live sessions and the thread that updates them."""

    def __init__(
        self,
        *,
        enabled: bool = True,
        host: str = "127.0.0.1",
        first_port: int = 8080,
        max_servers: int = 8,
        rate_hz: float = 50.0,
    ) -> None:
        self.enabled = enabled
        self.host = host
        self.first_port = first_port
        self.max_servers = max_servers
        self.period = 1.0 / rate_hz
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

    def open(self, session_id: str, scene: Scene) -> int | None:
        """Start a viser server for a session and draw its scene; returns its port or None.

        Blocking (viser binds a port and starts a thread): call it off the event loop.
        """
        if not self.enabled:
            return None
        with self._lock:
            if session_id in self._views:
                return self._views[session_id].port
            if len(self._views) >= self.max_servers:
                return None
            used = {v.port for v in self._views.values()}
        port = self.first_port
        while port in used:
            port += 1
        try:
            import viser  # noqa: PLC0415 - heavy, optional at runtime

            server = viser.ViserServer(host=self.host, port=port, verbose=False)
            port = int(server.get_port())
            handles = self._draw(server, scene)
        except Exception as exc:  # noqa: BLE001 - the view is optional: never break the app
            self.error = f"{type(exc).__name__}: {exc}"
            log.warning("3-D view unavailable for session %s: %s", session_id, self.error)
            return None
        with self._lock:
            self._views[session_id] = _View(server, scene, handles, port)
        return port

    @staticmethod
    def _draw(server: Any, scene: Scene) -> dict[str, Any]:
        try:  # keep the iframe uncluttered: the teach page has its own controls
            # viser 1.1 accepts floating / collapsible / fixed; a small floating panel covers
            # the least of the scene.
            server.gui.configure_theme(
                control_layout="floating",
                control_width="small",
                show_logo=False,
                show_share_button=False,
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

    def port(self, session_id: str) -> int | None:
        """The session's viser port, or None."""
        with self._lock:
            view = self._views.get(session_id)
        return None if view is None else view.port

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
