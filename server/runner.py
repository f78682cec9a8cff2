"""Run the app with uvicorn in a background thread (tests, benchmarks, notebooks)."""

from __future__ import annotations

import socket
import threading
import time
from types import TracebackType
from typing import Any

from coachlab.server.app import create_app
from coachlab.server.ports import bound_socket
from coachlab.server.settings import Settings


def uvicorn_config(app: Any, settings: Settings, **options: Any) -> Any:
    """The uvicorn ``Config`` of ``app`` (``coachlab serve`` and :class:`ServerThread`).

    Host, port and proxy trust come from ``settings``; ``options`` (e.g. ``log_level``) are
    passed on. The one place the websocket options are chosen.
    """
    import uvicorn  # noqa: PLC0415

    return uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        ws_max_size=max(65536, settings.max_message_bytes * 4),
        # No permessage-deflate: compressing every 50 Hz state frame cost the tick loop as much
        # as sending it (profile in docs/performance.md); the frames are < 1 kB.
        ws_per_message_deflate=False,
        proxy_headers=True,
        forwarded_allow_ips=settings.forwarded_allow_ips,
        **options,
    )


class ServerThread:
    """uvicorn serving ``create_app(settings)`` in a daemon thread; a context manager.

    Attributes:
        settings: The app's settings (``port`` 0 is replaced by the port the OS assigned).
        url: ``http://host:port``.
    """

    def __init__(self, settings: Settings, *, log_level: str = "warning") -> None:
        import uvicorn  # noqa: PLC0415

        # With port 0 the listening socket is bound here and handed to uvicorn: a port that was
        # only found free can be taken by another process before uvicorn binds it, which
        # parallel test workers and benchmarks starting servers at once do (server/ports.py).
        self._sockets: list[socket.socket] | None = None
        if settings.port == 0:
            sock = bound_socket(settings.host)
            self._sockets = [sock]
            settings = settings.model_copy(update={"port": int(sock.getsockname()[1])})
        self.settings = settings
        self.app = create_app(settings)
        self.server = uvicorn.Server(
            uvicorn_config(self.app, settings, log_level=log_level, lifespan="on")
        )
        self._thread = threading.Thread(
            target=self.server.run, args=(self._sockets,), name="uvicorn", daemon=True
        )
        self.url = f"http://{settings.host}:{settings.port}"

    @property
    def ws_url(self) -> str:
        """``ws://host:port``."""
        return self.url.replace("http://", "ws://", 1)

    def start(self, timeout: float = 20.0) -> ServerThread:
        """Start and wait until the server accepts connections.

        Raises:
            RuntimeError: If it did not start within ``timeout`` seconds.
        """
        self._thread.start()
        deadline = time.monotonic() + timeout
        while not self.server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.02)
        return self

    def stop(self, timeout: float = 20.0) -> None:
        """Shut down gracefully (runs the lifespan's shutdown: sessions stop, the log flushes)."""
        self.server.should_exit = True
        self._thread.join(timeout)
        for sock in self._sockets or []:
            sock.close()

    def __enter__(self) -> ServerThread:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()
