"""A small typed Python client for coachlab servers: the REST API and the live teacher.

REST (``/api/experiments`` needs the server's admin token)::

    from coachlab.client import CoachlabClient

    with CoachlabClient("http://127.0.0.1:8000", token="s3cret") as api:
        exp = api.create_experiment("cartpole", ["coach", "pibb-cma"], eta=[0.0, 0.2],
                                    runs=10, rollouts=100, seed=1)
        exp = api.wait(exp.id, on_progress=lambda e: print(e.progress.fraction))
        table = api.curves(exp.id)          # the rows of curves.csv
        open("fig.png", "wb").write(api.plot(exp.id, "curves_eta0.2"))

Live simulated teacher (the same websocket messages a browser sends)::

    from coachlab.client import teach
    from coachlab.teaching.live_teacher import LiveTeacherConfig

    report = teach("ws://127.0.0.1:8000", session_id, LiveTeacherConfig(eta=0.2), episodes=5)
"""

from __future__ import annotations

import heapq
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from types import TracebackType
from typing import Any
from urllib.parse import urlsplit, urlunsplit

import httpx

from coachlab import __version__

CLIENT_NAME = f"coachlab-teacher/{__version__}"
#: How long a simulated teacher waits at the end for the acks of its last key-downs [s] (a
#: server acks a key within a tick, 20 ms at 50 Hz; the margin is for a loaded machine).
ACK_DRAIN_S = 2.0


class ApiError(Exception):
    """The server answered with an error status.

    Attributes:
        status: HTTP status code.
        detail: The server's ``detail`` (a message, or a list of validation errors for 422).
    """

    def __init__(self, status: int, detail: Any) -> None:
        super().__init__(f"HTTP {status}: {_detail_text(detail)}")
        self.status = status
        self.detail = detail


def _detail_text(detail: Any) -> str:
    if isinstance(detail, list):
        parts = []
        for err in detail:
            if isinstance(err, dict):
                loc = ".".join(str(p) for p in err.get("loc", []) if p != "body")
                parts.append(f"{loc}: {err.get('msg')}" if loc else str(err.get("msg")))
            else:
                parts.append(str(err))
        return "; ".join(parts)
    return str(detail)


@dataclass(frozen=True)
class Progress:
    """Rollouts done of the total, and the server's ETA [s] (None while unknown)."""

    done: int
    total: int
    fraction: float
    elapsed_s: float | None
    eta_s: float | None


@dataclass(frozen=True)
class Experiment:
    """An experiment as the server reports it (see ``ExperimentPublic`` in docs/api.md)."""

    id: str
    status: str
    progress: Progress
    spec: dict[str, Any]
    error: str | None
    n_resumes: int
    wall_time_s: float | None
    plots: list[str]
    created_at: float
    started_at: float | None
    finished_at: float | None
    executor: str

    @property
    def is_active(self) -> bool:
        """Queued or running."""
        return self.status in ("queued", "running")

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Experiment:
        """Parse the server's JSON."""
        return cls(
            id=data["id"],
            status=data["status"],
            progress=Progress(**data["progress"]),
            spec=data["spec"],
            error=data.get("error"),
            n_resumes=data.get("n_resumes", 0),
            wall_time_s=data.get("wall_time_s"),
            plots=list(data.get("plots", [])),
            created_at=data["created_at"],
            started_at=data.get("started_at"),
            finished_at=data.get("finished_at"),
            executor=data.get("executor", "local"),
        )


Row = tuple[str, float, int, int, float, float | None, int]


@dataclass(frozen=True)
class CurvesTable:
    """The rows of ``curves.csv``: agent, eta, run, rollout, cost, policy_cost, n_feedback."""

    columns: list[str]
    rows: list[Row]

    def costs(self, agent: str, eta: float) -> list[list[float]]:
        """Cost per rollout for each run of one agent at one eta (``[run][rollout]``)."""
        runs: dict[int, list[float]] = {}
        for a, e, run, _, cost, _, _ in self.rows:
            if a == agent and e == eta:
                runs.setdefault(run, []).append(cost)
        return [runs[r] for r in sorted(runs)]


@dataclass(frozen=True)
class SessionInfo:
    """A live session created with :meth:`CoachlabClient.create_session`."""

    session_id: str
    ws_path: str
    teach_url: str


class CoachlabClient:
    """Synchronous REST client (httpx); a context manager.

    Args:
        url: Server base URL, ``http://host:port``.
        token: Admin token (needed for experiments).
        timeout: Per-request timeout [s].
        transport: Optional httpx transport (tests).
    """

    def __init__(
        self,
        url: str,
        token: str | None = None,
        *,
        timeout: float = 30.0,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        headers = {"User-Agent": CLIENT_NAME}
        if token:
            headers["X-Admin-Token"] = token
        self.url = url.rstrip("/")
        self._http = httpx.Client(
            base_url=self.url, headers=headers, timeout=timeout, transport=transport
        )

    def __enter__(self) -> CoachlabClient:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        """Close the connection pool."""
        self._http.close()

    def _request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        r = self._http.request(method, path, **kwargs)
        if r.status_code >= 400:
            try:
                detail = r.json().get("detail", r.text)
            except (ValueError, AttributeError):
                detail = r.text
            raise ApiError(r.status_code, detail)
        return r

    # ------------------------------------------------------------------ experiments

    def create_experiment(
        self,
        task: str | None = None,
        agents: Sequence[str] | None = None,
        *,
        preset: str | None = None,
        **options: Any,
    ) -> Experiment:
        """Queue an experiment; only what is given is sent, the rest takes the server's defaults.

        Args:
            task: cartpole, pendulum, wedge or arm (omit with ``preset``).
            agents: Agent names (default: pibb-cma and coach).
            preset: A paper figure (fig4, fig5, ...); the other options change it.
            options: Any other option of ``coachlab experiment`` under the same name, e.g.
                ``eta=[0, 0.2], runs=10, rollouts=100, seed=1, executor="ray"``.

        Raises:
            ApiError: 401/403 (token), 422 (invalid spec or budget over the cap), 429 (queue full).
        """
        given = {"task": task, "agents": None if agents is None else list(agents), "preset": preset}
        body = {k: v for k, v in given.items() if v is not None}
        body.update({k: list(v) if isinstance(v, tuple) else v for k, v in options.items()})
        return Experiment.from_json(self._request("POST", "/api/experiments", json=body).json())

    def experiment(self, experiment_id: str) -> Experiment:
        """Status and progress of an experiment."""
        return Experiment.from_json(
            self._request("GET", f"/api/experiments/{experiment_id}").json()
        )

    def experiments(self, limit: int = 100) -> list[Experiment]:
        """The newest experiments first."""
        data = self._request("GET", "/api/experiments", params={"limit": limit}).json()
        return [Experiment.from_json(d) for d in data]

    def wait(
        self,
        experiment_id: str,
        *,
        timeout: float | None = None,
        poll_s: float = 0.5,
        on_progress: Callable[[Experiment], None] | None = None,
    ) -> Experiment:
        """Poll until the experiment is no longer queued or running; returns its final state.

        Raises:
            TimeoutError: After ``timeout`` seconds.
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            exp = self.experiment(experiment_id)
            if on_progress is not None:
                on_progress(exp)
            if not exp.is_active:
                return exp
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"experiment {experiment_id} still {exp.status}")
            time.sleep(poll_s)

    def cancel(self, experiment_id: str) -> Experiment:
        """Cancel a queued or running experiment (``ApiError`` 409 if it is not active)."""
        return Experiment.from_json(
            self._request("DELETE", f"/api/experiments/{experiment_id}").json()
        )

    def curves(self, experiment_id: str) -> CurvesTable:
        """The learning curves (409 until the experiment is done)."""
        data = self._request("GET", f"/api/experiments/{experiment_id}/curves").json()
        return CurvesTable(data["columns"], [tuple(r) for r in data["rows"]])

    def curves_csv(self, experiment_id: str) -> str:
        """The text of curves.csv, as ``coachlab experiment`` writes it."""
        path = f"/api/experiments/{experiment_id}/curves"
        return self._request("GET", path, params={"format": "csv"}).text

    def summary(self, experiment_id: str) -> dict[str, Any]:
        """The content of summary.json."""
        data: dict[str, Any] = self._request(
            "GET", f"/api/experiments/{experiment_id}/summary"
        ).json()
        return data

    def plots(self, experiment_id: str) -> list[str]:
        """Plot names."""
        data = self._request("GET", f"/api/experiments/{experiment_id}/plots").json()
        return list(data["plots"])

    def plot(self, experiment_id: str, name: str) -> bytes:
        """One plot as PNG bytes."""
        return self._request("GET", f"/api/experiments/{experiment_id}/plots/{name}.png").content

    # ------------------------------------------------------------------ sessions

    def create_session(
        self, task: str = "cartpole", agent: str = "coach", **options: Any
    ) -> SessionInfo:
        """Create a live teaching session (``options``: seed, max_episodes, max_steps, ...)."""
        data = self._request(
            "POST", "/api/sessions", json={"task": task, "agent": agent, **options}
        )
        body = data.json()
        return SessionInfo(body["session_id"], body["ws_path"], body["teach_url"])

    def session(self, session_id: str) -> dict[str, Any]:
        """A session's state (live or logged)."""
        data: dict[str, Any] = self._request("GET", f"/api/sessions/{session_id}").json()
        return data

    def mark_simulated(self, session_id: str, config: dict[str, Any]) -> dict[str, Any]:
        """Record that a simulated teacher drives a live session (404 unknown, 409 finished)."""
        body = {"client": CLIENT_NAME, **config}
        path = f"/api/sessions/{session_id}/simulated-teacher"
        data: dict[str, Any] = self._request("POST", path, json=body).json()
        return data

    def start_calibration(self, session_id: str) -> dict[str, Any]:
        """Start a reaction-delay calibration of a free session: its trial schedule."""
        path = f"/api/sessions/{session_id}/calibration"
        data: dict[str, Any] = self._request("POST", path, json={}).json()
        return data

    def upload_calibration(
        self, session_id: str, calibration_id: str, trials: list[dict[str, Any]]
    ) -> dict[str, Any]:
        """Upload a calibration's trial stamps; the server's estimate (status done or failed)."""
        path = f"/api/sessions/{session_id}/calibration"
        body = {"calibration_id": calibration_id, "trials": trials}
        data: dict[str, Any] = self._request("PUT", path, json=body).json()
        return data

    def simulated_teachers(self, session_id: str) -> list[dict[str, Any]]:
        """The simulated teachers recorded for a session (404: taught by a person)."""
        path = f"/api/sessions/{session_id}/simulated-teacher"
        data: list[dict[str, Any]] = self._request("GET", path).json()
        return data


# ---------------------------------------------------------------------- the live teacher


class TeacherError(Exception):
    """The live teacher could not (or could no longer) teach; ``exit_code`` for the CLI.

    Exit codes: 3 = the session is unknown, closed or finished; 4 = no connection / lost it.
    """

    def __init__(self, message: str, exit_code: int) -> None:
        super().__init__(message)
        self.exit_code = exit_code


@dataclass
class TeacherReport:
    """What a live teacher did.

    Attributes:
        session_id: The session taught.
        episodes: The ``episode_end`` messages received, in order.
        n_presses: Key-downs sent.
        n_applied: Key-downs the server acknowledged as applied corrections.
        n_advice: Advice decided (eq. 12), pressed or dropped by the rate limit.
        n_dropped: Advice dropped by the rate limit.
        n_mistakes: Advice flipped on purpose (eta).
        reason: Why it stopped: "episodes", "finished" or "duration".
    """

    session_id: str
    episodes: list[dict[str, Any]] = field(default_factory=list)
    n_presses: int = 0
    n_applied: int = 0
    n_advice: int = 0
    n_dropped: int = 0
    n_mistakes: int = 0
    reason: str = ""

    @property
    def costs(self) -> list[float]:
        """Episode costs, in order."""
        return [float(e["cost"]) for e in self.episodes]


def split_url(url: str, session_id: str) -> tuple[str, str]:
    """``(http base, websocket URL)`` from ``ws://host:port`` (or any http/ws URL of the server).

    Raises:
        ValueError: For a URL that is not http(s) or ws(s).
    """
    parts = urlsplit(url)
    scheme = {"ws": "http", "wss": "https", "http": "http", "https": "https"}.get(parts.scheme)
    if scheme is None or not parts.netloc:
        raise ValueError(f"expected ws://host:port (or http://...), got {url!r}")
    http = urlunsplit((scheme, parts.netloc, "", "", ""))
    ws_scheme = "wss" if scheme == "https" else "ws"
    return http, urlunsplit((ws_scheme, parts.netloc, f"/ws/teach/{session_id}", "", ""))


def teach(
    url: str,
    session_id: str,
    config: Any,
    *,
    episodes: int | None = None,
    duration_s: float | None = None,
    speed: float | None = None,
    seed: int | None = None,
    mark: bool = True,
    on_episode: Callable[[dict[str, Any]], None] | None = None,
    connect_timeout: float = 10.0,
) -> TeacherReport:
    """Teach a live session with the eq. 12-13 simulated teacher over the websocket.

    Args:
        url: Server URL, ``ws://host:port`` (http URLs work too).
        session_id: The live session.
        config: A :class:`~coachlab.teaching.live_teacher.LiveTeacherConfig`.
        episodes: Stop after this many episodes ended (None: until the session finishes).
        duration_s: Stop after this long [s] (None: no limit).
        speed: Ask the session to run at this speed (0.25-4; the delay stays in wall time).
        seed: Seed of the teacher's randomness (None: fresh entropy).
        mark: Record the session as simulated (``POST .../simulated-teacher``) first.
        on_episode: Called with each ``episode_end`` message.
        connect_timeout: Websocket opening timeout [s].

    Raises:
        TeacherError: Unknown, closed or finished session (exit code 3); connection refused or
            lost (exit code 4).
    """
    import numpy as np
    from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI
    from websockets.sync.client import connect

    from coachlab.teaching.live_teacher import LiveTeacher

    try:
        http, ws_url = split_url(url, session_id)
    except ValueError as exc:
        raise TeacherError(str(exc), 2) from exc
    if mark:
        _mark(http, session_id, {**asdict(config), "seed": seed})
    report = TeacherReport(session_id)
    try:
        ws = connect(ws_url, open_timeout=connect_timeout, max_size=2**22)
    except (OSError, InvalidHandshake, InvalidURI, TimeoutError) as exc:
        raise TeacherError(f"cannot connect to {ws_url}: {exc}", 4) from exc
    with ws:
        try:
            hello = json.loads(ws.recv(timeout=connect_timeout))
        except ConnectionClosed as exc:
            raise _closed_error(exc, session_id) from exc
        if hello.get("type") != "hello":
            raise TeacherError(f"unexpected first message {hello.get('type')!r}", 4)
        teacher = LiveTeacher(hello["task"], config, rng=np.random.default_rng(seed))
        if speed is not None:
            ws.send(json.dumps({"type": "control", "action": "speed", "value": speed}))
        try:
            _loop(ws, teacher, report, episodes, duration_s, on_episode)
        except ConnectionClosed as exc:
            raise _closed_error(exc, session_id) from exc
    report.n_advice, report.n_dropped = teacher.n_advice, teacher.n_dropped
    report.n_mistakes = teacher.n_mistakes
    return report


def _mark(http: str, session_id: str, config: dict[str, Any]) -> None:
    with CoachlabClient(http, timeout=10) as api:
        try:
            api.mark_simulated(session_id, config)
        except ApiError as exc:
            if exc.status == 404:
                raise TeacherError(
                    f"no live session {session_id} on {http} (unknown, or closed); "
                    "create one with POST /api/sessions",
                    3,
                ) from exc
            if exc.status == 409:
                raise TeacherError(f"session {session_id} has already finished", 3) from exc
            raise TeacherError(f"{http} refused the teacher: {exc}", 4) from exc
        except httpx.HTTPError as exc:
            raise TeacherError(f"cannot reach {http}: {exc}", 4) from exc


def _closed_error(exc: Any, session_id: str) -> TeacherError:
    code = exc.rcvd.code if getattr(exc, "rcvd", None) is not None else None
    if code == 4404:
        return TeacherError(f"no live session {session_id} (unknown, or closed)", 3)
    if code == 1001:
        return TeacherError("the server is shutting down; the session was closed", 4)
    return TeacherError(f"connection lost (close code {code})", 4)


def _loop(
    ws: Any,
    teacher: Any,
    report: TeacherReport,
    episodes: int | None,
    duration_s: float | None,
    on_episode: Callable[[dict[str, Any]], None] | None,
) -> None:
    """Receive frames, schedule presses, send them when due (one thread, no asyncio).

    A key message carries the id of the latest frame received when it is sent, as a browser's
    does (``web/static/teach.js``: the frame on screen at the press), not the frame the teacher
    reacted to, which no browser knows.
    """
    due: list[tuple[float, int, Any]] = []
    held: dict[str, Any] = {}
    counter = 0
    n_acked = 0  # key-downs acknowledged, applied or not
    shown: int | None = None
    start = time.monotonic()
    while True:
        now = time.monotonic()
        while due and due[0][0] <= now:
            _, _, press = heapq.heappop(due)
            _send_key(ws, press, shown)
            if press.action == "down":
                held[press.key] = press
                report.n_presses += 1
            else:
                held.pop(press.key, None)
        if duration_s is not None and now - start >= duration_s:
            report.reason = "duration"
            break
        timeout = max(0.0, due[0][0] - now) if due else 1.0
        try:
            text = ws.recv(timeout=timeout)
        except TimeoutError:
            continue
        msg = json.loads(text)
        kind = msg.get("type")
        if kind == "state":
            if msg.get("finished"):
                report.reason = "finished"
                break
            shown = int(msg["frame_id"])
            for press in teacher.on_state(msg, time.monotonic()):
                counter += 1
                heapq.heappush(due, (press.at, counter, press))
        elif kind == "episode_end":
            report.episodes.append(msg)
            if on_episode is not None:
                on_episode(msg)
            if episodes is not None and len(report.episodes) >= episodes:
                report.reason = "episodes"
                break
        elif kind == "feedback_ack":
            n_acked += _count_ack(report, msg)
    # Release whatever is still held, as a person lifting their fingers.
    for press in held.values():
        _send_key(ws, replace(press, action="up"), shown)
    _drain_acks(ws, report, n_acked)


def _drain_acks(ws: Any, report: TeacherReport, n_acked: int) -> None:
    """Wait up to :data:`ACK_DRAIN_S` for the acks of the key-downs still on their way back.

    So ``n_applied`` counts every press the server applied, not only those acked before the
    loop ended (a press sent just before the last episode's end is acked after it).
    """
    from websockets.exceptions import ConnectionClosed

    deadline = time.monotonic() + ACK_DRAIN_S
    while n_acked < report.n_presses and (left := deadline - time.monotonic()) > 0:
        try:
            msg = json.loads(ws.recv(timeout=left))
        except (TimeoutError, ConnectionClosed):
            return
        if msg.get("type") == "feedback_ack":
            n_acked += _count_ack(report, msg)


def _count_ack(report: TeacherReport, msg: dict[str, Any]) -> int:
    """Count a ``feedback_ack`` in ``report``; 1 if it acknowledges a key-down, else 0."""
    is_down = msg.get("action") == "down"
    report.n_applied += bool(msg.get("applied")) and is_down
    return int(is_down)


def _send_key(ws: Any, press: Any, shown: int | None) -> None:
    ws.send(
        json.dumps(
            {
                "type": "key",
                "key": press.key,
                "action": press.action,
                "client_time": time.monotonic() * 1e3,
                "frame_id": shown,
            }
        )
    )
