"""Application settings (pydantic-settings): environment variables prefixed ``COACHLAB_``."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    """Server settings; build with ``Settings()`` (reads the environment) or pass fields.

    Every field can be set as ``COACHLAB_<FIELD>``, e.g. ``COACHLAB_DATABASE_URL``.
    """

    model_config = SettingsConfigDict(env_prefix="COACHLAB_", extra="ignore")

    host: str = "127.0.0.1"
    """Interface to listen on."""
    port: int = 8000
    """HTTP port."""
    data_dir: Path = Path("data")
    """Folder for the default SQLite file and other data."""
    database_url: str | None = None
    """Any SQLAlchemy URL; None = SQLite file ``<data_dir>/coachlab.db`` in WAL mode."""
    admin_token: str | None = None
    """Token for admin actions (and for free sessions when ``free_sessions`` = token)."""
    free_sessions: Literal["on", "off", "token"] = "on"
    """Who may create sessions from the landing page / REST: anyone, nobody, admin token."""
    viser: bool = True
    """Run the viser 3-D view (the page falls back to a 2-D canvas without it)."""
    view_panel: bool = False
    """Show viser's developer panel (connection, Save Canvas, Reset View, Dev Settings, scene
    tree) in the 3-D view; off by default and for study sessions."""
    view_rate_hz: float = Field(default=50.0, gt=0, le=60)
    """Most frames per second each watched 3-D view is sent (the tick loop stays at 50 Hz)."""
    root_path: str = ""
    """Public path prefix the app is served under behind a reverse proxy (e.g. ``/coachlab``;
    empty: the host's root). The proxy may pass the prefix on or strip it."""
    forwarded_allow_ips: str = "127.0.0.1"
    """Proxies whose X-Forwarded-For/-Proto headers are trusted (comma-separated IPs, or *)."""
    pause_when_disconnected: bool = True
    """Stop a session's clock while nobody is connected to it."""
    max_sessions: int = Field(default=26, ge=1)
    """Most live sessions at once; the next gets 503 + Retry-After. Measured: what the app holds
    at 50 Hz with 3-D views on the project's 2-core machine (``python -m coachlab.bench.live
    --capacity bench/results/live_views_50hz*.json``, docs/deploy.md); re-measure per server."""
    idle_timeout: float = 3600.0
    """Close a live session nobody was connected to for this long [s]."""
    max_message_bytes: int = Field(default=4096, ge=64)
    """Largest client frame; bigger frames close the connection with code 1009."""
    max_messages_per_second: float = Field(default=60.0, gt=0)
    """Sustained client message rate allowed (token bucket); excess gets rate_limited errors."""
    flood_factor: float = 5.0
    """Close with 1008 when a client exceeds the rate by this factor over one second."""
    sample_every: int = 10
    """Log one step sample every this many steps."""
    max_concurrent_experiments: int = Field(default=1, ge=1)
    """Headless experiments (``/api/experiments``) running at once; the rest wait in the queue."""
    max_queued_experiments: int = Field(default=16, ge=1)
    """Most experiments queued or running; further submissions get 429."""
    experiment_workers: int = Field(default=1, ge=1)
    """Worker processes for experiment blocks (keep a core free for the live loop)."""
    max_experiment_rollouts: int = Field(default=200_000, ge=1)
    """Budget cap of one experiment: runs x rollouts summed over its (agent, eta) pairs."""
    resume_experiments: bool = True
    """On start, resume experiments a previous server left unfinished (else mark them)."""
    ray_address: str | None = None
    """Default Ray address for experiments with executor "ray" (None = a local Ray instance)."""

    def resolved_database_url(self) -> str:
        """The database URL to use (creating the data folder for the default SQLite file)."""
        if self.database_url:
            return self.database_url
        self.data_dir.mkdir(parents=True, exist_ok=True)
        return f"sqlite:///{(self.data_dir / 'coachlab.db').resolve()}"
