"""The teach websocket protocol: every message, both directions, as pydantic models.

JSON text frames, one message each, discriminated by ``type``. The server opens with ``hello``
(which carries ``protocol``, the version below); a client that speaks another version should
reload. ``docs/protocol.md`` is generated from these models (:func:`render_markdown`; run
``python -m coachlab.server.protocol > docs/protocol.md``) and a test checks it is current.
"""

from __future__ import annotations

import json
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, field_validator

PROTOCOL_VERSION = 2

#: Largest integer a client may send: the log's integer columns are 32-bit on PostgreSQL
#: (``Integer``), and a frame id is a step count (2**31 steps at 50 Hz is 497 days).
MAX_CLIENT_INT = 2**31 - 1
#: Largest magnitude of a client clock value [ms] (performance.now() or epoch milliseconds).
MAX_CLIENT_TIME = 1e15


class _Message(BaseModel):
    # Numbers from clients end up in database columns: no NaN or infinity, integers bounded.
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


# ---------------------------------------------------------------------- client -> server


class KeyMsg(_Message):
    """A key went down or up (the page suppresses key repeat and sends each change once)."""

    type: Literal["key"] = "key"
    key: str = Field(max_length=32, description="KeyboardEvent.key, e.g. 'ArrowLeft'.")
    action: Literal["down", "up"] = Field(description="Pressed or released.")
    client_time: float | None = Field(
        default=None,
        ge=-MAX_CLIENT_TIME,
        le=MAX_CLIENT_TIME,
        description="performance.now() of the key event [ms].",
    )
    frame_id: int | None = Field(
        default=None,
        ge=0,
        le=MAX_CLIENT_INT,
        strict=True,
        description="frame_id of the last state the person had seen (on screen at the press; "
        "the correction's credit is counted back from it).",
    )


class ControlMsg(_Message):
    """A session control."""

    type: Literal["control"] = "control"
    action: Literal["pause", "resume", "reset", "speed", "mode", "end_episode"] = Field(
        description="reset restarts the current episode (undoing its corrections); end_episode "
        "finishes it now (it counts)."
    )
    value: float | str | None = Field(
        default=None, description="speed: 0.25 ... 4; mode: 'teach' or 'teleop'."
    )

    @field_validator("value")
    @classmethod
    def _short(cls, value: float | str | None) -> float | str | None:
        if isinstance(value, str) and len(value) > 32:
            raise ValueError("at most 32 characters")
        return value


class PingMsg(_Message):
    """Latency probe; the server answers with ``pong`` echoing ``client_time``."""

    type: Literal["ping"] = "ping"
    client_time: float = Field(
        ge=-MAX_CLIENT_TIME, le=MAX_CLIENT_TIME, description="performance.now() when sent [ms]."
    )


ClientMessage = Annotated[KeyMsg | ControlMsg | PingMsg, Field(discriminator="type")]
client_adapter: TypeAdapter[KeyMsg | ControlMsg | PingMsg] = TypeAdapter(ClientMessage)


# ---------------------------------------------------------------------- server -> client


class KeyBindingInfo(_Message):
    """One key of the task's key map."""

    key: str
    label: str


class BodyInfo(_Message):
    """One shape of the task's scene (for the 2-D fallback drawing)."""

    name: str
    shape: Literal["box", "cylinder", "sphere"]
    size: list[float]
    color: list[int]


class HelloMsg(_Message):
    """First message on every connection (and after a reconnect): what the session is."""

    type: Literal["hello"] = "hello"
    protocol: int = Field(default=PROTOCOL_VERSION, description="Protocol version.")
    session_id: str
    task: str
    agent: str
    mode: Literal["teach", "teleop"]
    dt: float = Field(description="Control period [s].")
    keymap: list[KeyBindingInfo]
    action_names: list[str]
    action_low: list[float]
    action_high: list[float]
    bodies: list[BodyInfo]
    camera_position: list[float]
    camera_look_at: list[float]
    view_path: str | None = Field(
        description="Path of the 3-D view's page relative to the app's root (``view/<id>/``), "
        "None if unavailable."
    )
    frames: bool = Field(
        default=False,
        description="The task has no 3-D scene but renders itself: `frame` messages carry its "
        "picture (the 2-D view draws them).",
    )
    costs: list[float] = Field(description="Costs of the episodes so far.")
    max_episodes: int | None
    stored_seq: int = Field(
        description="Every logged input (key or control) of the session up to this `seq` is "
        "settled: in the database, or listed as failed in a `stored` message."
    )


class Pose(_Message):
    """World pose of one body."""

    position: list[float] = Field(description="x, y, z [m].")
    wxyz: list[float] = Field(description="Unit quaternion.")


class StateMsg(_Message):
    """The session now (sent at the tick rate; a slow client only gets the latest)."""

    type: Literal["state"] = "state"
    frame_id: int = Field(description="Steps since the session started.")
    episode: int
    step: int
    state: list[float]
    poses: dict[str, Pose]
    action: list[float]
    h: list[float] = Field(description="Corrections applied since the previous frame.")
    cost_so_far: float
    held: list[str]
    mode: Literal["teach", "teleop"]
    phase: str
    paused: bool
    finished: bool
    speed: float
    selection: int = Field(description="Selected action dimension (joint) of the key map.")
    n_corrections: int = Field(description="Corrections applied in this episode.")


class EpisodeEndMsg(_Message):
    """An episode finished."""

    type: Literal["episode_end"] = "episode_end"
    episode: int
    cost: float
    steps: int
    reason: str = Field(description="failed, max_steps, ended or mode.")
    mode: Literal["teach", "teleop"]
    phase: str
    n_feedback: int


class FeedbackAckMsg(_Message):
    """A key message was received and applied (or not) and is queued for the log.

    Received is not stored: a ``stored`` message with a ``seq`` at least this ack's says when it
    is in the database. Until then the key can still be lost with the server.
    """

    type: Literal["feedback_ack"] = "feedback_ack"
    seq: int = Field(description="The key's number among the session's logged inputs.")
    key: str
    action: Literal["down", "up"]
    frame_id: int = Field(description="Server step at arrival (it acts in the next step).")
    seen_frame_id: int | None
    h: list[float]
    applied: bool
    reason: str | None = Field(
        description="Why not applied (paused, ps_phase, repeat, finished; in a blinded study "
        "session ps_phase is sent as inactive, which names no condition) or what it did."
    )


class StoredMsg(_Message):
    """The session's log is on disk up to ``seq`` (sent to every viewer as batches commit)."""

    type: Literal["stored"] = "stored"
    seq: int = Field(
        description="Every logged input (key or control) of the session with a `seq` up to "
        "this one is settled: in the database, unless listed in `failed`."
    )
    failed: list[int] = Field(
        description="`seq` of inputs settled since the previous `stored` that the database "
        "refused (lost; the server log says why). Normally empty."
    )


class PongMsg(_Message):
    """Answer to ``ping``."""

    type: Literal["pong"] = "pong"
    client_time: float
    server_time: float = Field(description="Server wall clock [s since the epoch].")


class FrameMsg(_Message):
    """A task that renders itself (hello.frames, e.g. gym: tasks), drawn now.

    Sent at most FRAME_HZ = 15 times a second (fewer for slow renderers) and at once on connect;
    like `state`, a slow client only gets the newest.
    """

    type: Literal["frame"] = "frame"
    frame_id: int = Field(description="The step it shows (as in `state`).")
    image: str = Field(
        description="JPEG data URL, at most 320 px on its longest side.", max_length=2_000_000
    )


class ErrorMsg(_Message):
    """A frame was refused; the session and the connection carry on."""

    type: Literal["error"] = "error"
    code: str = Field(
        description="bad_json, binary, invalid, unknown_type, rate_limited, unknown_key, "
        "bad_value, bad_control, forbidden (a control the session fixes, e.g. speed in a study), "
        "finished."
    )
    message: str


ServerMessage = Annotated[
    HelloMsg
    | StateMsg
    | FrameMsg
    | EpisodeEndMsg
    | FeedbackAckMsg
    | StoredMsg
    | PongMsg
    | ErrorMsg,
    Field(discriminator="type"),
]
server_adapter: TypeAdapter[
    HelloMsg | StateMsg | FrameMsg | EpisodeEndMsg | FeedbackAckMsg | StoredMsg | PongMsg | ErrorMsg
] = TypeAdapter(ServerMessage)

CLIENT_MESSAGES: tuple[type[_Message], ...] = (KeyMsg, ControlMsg, PingMsg)
SERVER_MESSAGES: tuple[type[_Message], ...] = (
    HelloMsg,
    StateMsg,
    FrameMsg,
    EpisodeEndMsg,
    FeedbackAckMsg,
    StoredMsg,
    PongMsg,
    ErrorMsg,
)

#: Close codes (RFC 6455) the server uses.
CLOSE_UNKNOWN_SESSION = 4404
CLOSE_POLICY = 1008
CLOSE_TOO_BIG = 1009
CLOSE_GOING_AWAY = 1001
#: The server ended the session while a viewer was connected (withdrawn, deleted, idle, done).
CLOSE_SESSION_ENDED = 4410
#: An unexpected server error on one connection (the session goes on).
CLOSE_INTERNAL = 1011


def _type_name(schema: dict[str, object], defs: dict[str, object]) -> str:
    if "$ref" in schema:
        return str(schema["$ref"]).rsplit("/", 1)[-1]
    if "anyOf" in schema:
        options = schema["anyOf"]
        assert isinstance(options, list)
        return " | ".join(_type_name(o, defs) for o in options)
    if "enum" in schema:
        return " | ".join(json.dumps(v) for v in schema["enum"])  # type: ignore[union-attr]
    if "const" in schema:
        return json.dumps(schema["const"])
    kind = str(schema.get("type", "any"))
    if kind == "array":
        items = schema.get("items", {})
        assert isinstance(items, dict)
        return f"list[{_type_name(items, defs)}]"
    if kind == "object" and isinstance(schema.get("additionalProperties"), dict):
        value = schema["additionalProperties"]
        assert isinstance(value, dict)
        return f"dict[str, {_type_name(value, defs)}]"
    return {"number": "float", "integer": "int", "string": "str", "boolean": "bool"}.get(kind, kind)


def _table(model: type[BaseModel]) -> list[str]:
    schema = model.model_json_schema()
    defs = schema.get("$defs", {})
    required = set(schema.get("required", []))
    lines = [
        f"### `{model.__name__}`",
        "",
        (model.__doc__ or "").strip(),
        "",
        "| field | type | required | description |",
        "|---|---|---|---|",
    ]
    for name, prop in schema["properties"].items():
        desc = str(prop.get("description", "")).replace("|", "\\|")
        typ = _type_name(prop, defs).replace("|", "\\|")
        is_required = name in required or name == "type"  # the discriminator is always sent
        lines.append(f"| `{name}` | {typ} | {'yes' if is_required else 'no'} | {desc} |")
    lines.append("")
    return lines


def render_markdown() -> str:
    """The protocol document, generated from the models (kept in docs/protocol.md)."""
    lines = [
        "# Teach websocket protocol",
        "",
        f"Version **{PROTOCOL_VERSION}**. Generated from `server/protocol.py` by "
        "`python -m coachlab.server.protocol > docs/protocol.md`; a test checks it is current.",
        "",
        "Endpoint: `/ws/teach/{session_id}`. JSON text frames, one message each, discriminated "
        "by `type`. The server sends `hello` first (also after a reconnect, which continues the "
        "session), then `state` at the tick rate (50 Hz at speed x1; a slow client gets only the "
        "latest state), `episode_end` after each episode, `feedback_ack` for each key message "
        "(received), `stored` as the log reaches the disk (a key is safe once a `stored` "
        "message's `seq` covers its ack's), "
        "`pong` for each `ping` and `error` for a refused frame. A refused frame never ends the "
        "session.",
        "",
        "Close codes: 4404 unknown session (or a study session this client may not reach); "
        "1009 frame larger than the limit; 1008 flood (far more messages per second than the "
        "limit) or a backlog the client does not read; 4410 the server ended the session while "
        "connected (the participant withdrew or was deleted, the step finished, the session "
        "was closed idle or the server stopped; reconnecting resumes a free session from its "
        "log); 1011 an unexpected server error on this connection (the session goes on); 1001 "
        "or 1012 the server is shutting down. A page of another origin is refused before the "
        "handshake (HTTP 403). A frame nested too deeply to parse gets an `error` "
        "`bad_json`, like any frame that is not JSON.",
        "",
        "## Client to server",
        "",
    ]
    for model in CLIENT_MESSAGES:
        lines.extend(_table(model))
    lines += ["## Server to client", ""]
    for model in SERVER_MESSAGES:
        lines.extend(_table(model))
    lines += ["## Nested objects", ""]
    for model in (KeyBindingInfo, BodyInfo, Pose):
        lines.extend(_table(model))
    lines += _calibration_section()
    return "\n".join(lines).rstrip() + "\n"


def _calibration_section() -> list[str]:
    """The reaction-delay calibration's REST messages (server/calibration.py)."""
    from coachlab.server import calibration as cal  # noqa: PLC0415 - it imports this module

    lines = [
        "## Reaction-delay calibration (REST, beside the websocket)",
        "",
        "The teach page's reaction test (`web/static/calibrate.js`) talks JSON over REST. A "
        "free session: `POST /api/sessions/{session_id}/calibration` (`CalibrationStart`) "
        "answers 201 with a `CalibrationPublic` whose `foreperiods_ms` are the random waits "
        "(uniform 1-3 s) of the trials, and `PUT` on the same path (`CalibrationUpload`) sends "
        "every trial's stamps. A study's participant (whose session REST is its researchers' "
        "only) uses `POST` / `PUT /api/participant/calibration` instead, in the practice of a "
        "study with `practice.calibration` once its session runs (else 409); the study fixes "
        "the number of trials (the POST takes no body). The page runs the trials on its own "
        "clock; the `PUT` answers the `CalibrationPublic` with the estimate "
        "(422 if the trials do not match the schedule or a stimulus is claimed before its "
        "foreperiod ended; 409 if it was already uploaded). `POST /api/sessions` with "
        "`calibration_id` starts a free session whose credit uses the estimate.",
        "",
        "Clocks: `start_time`, `shown_time` and `press_time` are milliseconds of the page's "
        "`performance.now()` clock, the clock of `key.client_time`; `shown_time` is the "
        "timestamp of the animation frame (`requestAnimationFrame`) that first drew the "
        "stimulus and `press_time` the key event's `timeStamp`. A delay, `press_time - "
        "shown_time`, therefore includes the person's reaction, the display pipeline after that "
        "frame (compositor, monitor: one to three refreshes) and the keyboard's and OS's input "
        "latency, and no network time. `shown_frame` / `press_frame` count the page's animation "
        "frames (the calibration's frame ids: the stimulus is drawn by the page, not by a "
        "`state` message). In teaching a key's credit is counted back from the frame that was "
        "on screen at the press (the key's `frame_id`; `credit_at_shown_frame`), so the "
        "state's way to the screen and the key's way to the server (about the `ping` round "
        "trip) are inside the window, not added to the delay; from the step it arrived at when "
        "the frame is missing, of another episode or more than 128 steps old (and in sessions "
        "stored before 0.2.0's option).",
        "",
    ]
    for model in (cal.CalibrationStart, cal.CalibrationUpload, cal.TrialIn, cal.CalibrationPublic):
        lines.extend(_table(model))
    return lines


if __name__ == "__main__":
    print(render_markdown(), end="")
