"""Application settings (pydantic-settings): environment variables prefixed ``COACHLAB_``."""

from __future__ import annotations

from pathlib import Path
from typing import Literal, Self

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

#: Admin tokens that are examples, not secrets (refused in production).
DEFAULT_SECRETS = frozenset({"", "change-me", "changeme", "admin", "secret", "password", "test"})
#: Shortest admin token production mode accepts [characters].
MIN_SECRET_LENGTH = 16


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
    env: Literal["development", "production"] = "development"
    """``COACHLAB_ENV``: production refuses a default or empty admin token, turns free
    sessions off, requires ``public_url`` and marks cookies secure."""
    admin_token: str | None = None
    """Bootstrap and scripting credential of the administrator (header only, never in a URL)."""
    free_sessions: Literal["on", "off", "token", "local"] = "local"
    """Who may create sessions outside a study: anyone (on), nobody (off), a researcher's
    credential (token), or local: clients on this machine (loopback, not through a proxy)
    freely and everyone else with a researcher's credential."""
    reserved_study_sessions: int = Field(default=10, ge=0)
    """Live-session slots free sessions may not take (kept for study participants); must be
    below ``max_sessions``."""
    max_free_sessions_per_client: int = Field(default=3, ge=1)
    """Most live free sessions one client address may hold at once."""
    free_idle_timeout: float = Field(default=300.0, gt=0)
    """Close a free session nobody was connected to for this long [s] (it resumes from its
    log when its page reconnects)."""
    public_url: str | None = None
    """The address participants use, e.g. ``https://study.example.org/coachlab``: invite links
    and teach URLs are built from it instead of the request's (forgeable) Host header."""
    allowed_hosts: list[str] | None = None
    """Host headers accepted (None: loopback names, ``host`` and the host of ``public_url``;
    ``["*"]`` accepts any)."""
    allowed_origins: list[str] = Field(default_factory=list)
    """Extra browser origins allowed to open websockets (the app's own origin always is)."""
    auth_failures_per_minute: int = Field(default=10, ge=1)
    """Failed logins or tokens one client address may send per minute before 429."""
    open_link_per_minute: int = Field(default=20, ge=1)
    """New participants one client address may start per study and minute through a study's
    open recruitment link (``/s/<study>``) before 429 (a lab's shared address stays well below)."""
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
    max_sessions: int = Field(default=64, ge=1)
    """Most live sessions at once; the next gets 503 + Retry-After. Measured: what the app holds
    at 50 Hz with 3-D views on the project's 2-core machine, derived from the stored realtime
    benchmark (``python -m coachlab.bench.live --capacity bench/report.json``; a test checks
    this default against it; docs/deploy.md); re-measure per server."""
    idle_timeout: float = 3600.0
    """Close a live study session nobody was connected to for this long [s]."""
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

    @model_validator(mode="after")
    def _production(self) -> Self:
        """Production mode: a real secret, a public URL, no free sessions.

        Raises:
            ValueError: A default, short or missing admin token, or no ``public_url``.
        """
        if self.env != "production":
            return self
        token = self.admin_token or ""
        if token.lower() in DEFAULT_SECRETS or len(token) < MIN_SECRET_LENGTH:
            raise ValueError(
                "COACHLAB_ENV=production needs COACHLAB_ADMIN_TOKEN set to a random secret of "
                f"at least {MIN_SECRET_LENGTH} characters (e.g. python -c 'import secrets; "
                "print(secrets.token_urlsafe(32))'), not a default or empty one"
            )
        if not self.public_url:
            raise ValueError(
                "COACHLAB_ENV=production needs COACHLAB_PUBLIC_URL (the https address "
                "participants use); links are never built from the request's Host header"
            )
        if self.free_sessions != "token":  # "token" keeps them for logged-in researchers
            self.free_sessions = "off"
        return self

    @property
    def is_production(self) -> bool:
        """Whether ``env`` is production (secure cookies, no free sessions)."""
        return self.env == "production"

    def resolved_database_url(self) -> str:
        """The database URL to use (creating the data folder for the default SQLite file)."""
        if self.database_url:
            return self.database_url
        self.data_dir.mkdir(parents=True, exist_ok=True)
        return f"sqlite:///{(self.data_dir / 'coachlab.db').resolve()}"
