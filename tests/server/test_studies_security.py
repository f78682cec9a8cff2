"""Study defects of issue 11: racing participant indices, CSV formulas, YAML bombs, task_params."""

from __future__ import annotations

import csv
import io
import json
import threading

import httpx
import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session

from coachlab.server.runner import ServerThread
from coachlab.server.settings import Settings
from coachlab.storage import studies as st
from coachlab.storage.db import open_engine
from coachlab.storage.export import csv_text, read_table
from coachlab.storage.models import ParticipantRow, StudyRow

ADMIN = "security-admin-token"
AUTH = {"Authorization": f"Bearer {ADMIN}"}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    data = tmp_path_factory.mktemp("data")
    settings = Settings(port=0, data_dir=data, viser=False, admin_token=ADMIN)
    srv = ServerThread(settings).start()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def engine(server):
    return open_engine(server.settings.resolved_database_url())


def study(server, name: str, **extra) -> str:
    body = {
        "name": name,
        "consent": "ok",
        "conditions": [
            {"name": "a", "agent": "coach", "episodes": 1, "params": {"max_steps": 5},
             "countdown": 0},
            {"name": "b", "agent": "coach", "episodes": 1, "params": {"max_steps": 5},
             "countdown": 0},
        ],
        **extra,
    }  # fmt: skip
    r = httpx.post(server.url + "/api/studies", json=body, headers=AUTH)
    assert r.status_code == 201, r.text
    return r.json()["id"]


def test_parallel_additions_get_distinct_indices(server, engine):
    sid = study(server, "race")
    answers: list[httpx.Response] = []
    barrier = threading.Barrier(10)

    def add() -> None:
        barrier.wait()
        answers.append(
            httpx.post(
                f"{server.url}/api/studies/{sid}/participants",
                json={"n": 1},
                headers=AUTH,
                timeout=30,
            )  # fmt: skip
        )

    threads = [threading.Thread(target=add) for _ in range(10)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert [r.status_code for r in answers] == [201] * 10, [r.text for r in answers]
    with Session(engine) as db:
        rows = list(db.scalars(select(ParticipantRow).where(ParticipantRow.study_id == sid)))
    assert sorted(r.i_participant for r in rows) == list(range(10))
    assert len({r.label for r in rows}) == 10 and len({r.seed for r in rows}) == 10
    # Balanced orders of 2 conditions alternate with the index: five of each.
    orders = [tuple(r.order) for r in rows]
    assert orders.count(("a", "b")) == 5 and orders.count(("b", "a")) == 5


def test_the_index_is_unique_in_the_database(engine, server):
    sid = study(server, "unique-index")
    first = st.add_participants(engine, sid, 1)[0].row
    with Session(engine) as db:
        clone = ParticipantRow(
            id="f" * 32, study_id=sid, i_participant=first.i_participant, label="X",
            token_hash="0" * 64, created_at=0.0, order=first.order, seed=1,
        )  # fmt: skip
        db.add(clone)
        with pytest.raises(Exception, match="UNIQUE"):
            db.commit()


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ('=HYPERLINK("http://x")', '\'=HYPERLINK("http://x")'),
        ("+1", "'+1"),
        ("-2+3", "'-2+3"),
        ("@SUM(A1)", "'@SUM(A1)"),
        ("\tx", "'\tx"),
        ("\rx", "'\rx"),
        ("fine = ok", "fine = ok"),
        ("", ""),
    ],
)
def test_csv_text_escapes_formula_starts(text, expected):
    assert csv_text(text) == expected


def test_a_formula_answer_is_exported_as_text(server, engine):
    sid = study(
        server,
        "csv-injection",
        questionnaires=[{"name": "q", "when": "end", "items": [
            {"id": "c", "text": "Comments", "type": "text"}]}],
    )  # fmt: skip
    p = httpx.post(f"{server.url}/api/studies/{sid}/participants", json={"n": 1},
                   headers=AUTH).json()["participants"][0]  # fmt: skip
    row = st.get_participant(engine, sid, p["id"])
    d = st.definition_of(st.get_study(engine, sid))
    q = d.questionnaire("q")
    step = st.Step("questionnaire", questionnaire="q")
    formula = '=HYPERLINK("http://evil.example","click")'
    st.submit_questionnaire(engine, row, step, q, st.validate_answers(q, {"c": formula}))
    blob = httpx.get(f"{server.url}/api/studies/{sid}/export", headers=AUTH).content
    rows = list(
        csv.DictReader(
            io.StringIO(read_table(io.BytesIO(blob), "questionnaire_answers.csv").decode())
        )
    )
    assert rows[0]["value_text"] == "'" + formula
    jsonl = read_table(io.BytesIO(blob), "questionnaire_answers.jsonl").decode()
    assert json.loads(jsonl.splitlines()[0])["value_text"] == formula  # JSONL unchanged
    # Negative numbers are numbers, not text: no quote.
    runs = read_table(io.BytesIO(blob), "assignments.csv").decode()
    assert "'" not in runs


BOMB = "\n".join(
    ['a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
    + [
        f"{c}: &{c} [{','.join([f'*{p}'] * 9)}]"
        for p, c in zip("abcdefgh", "bcdefghi", strict=True)
    ]
    + ["name: bomb", "consent: ok", "conditions: [{name: a, episodes: 1}]"]
)


def test_yaml_alias_bomb_is_refused(server, engine):
    assert len(BOMB) < 1000  # expands to 9**9 = 387 million strings
    r = httpx.post(server.url + "/api/studies", content=BOMB,
                   headers={**AUTH, "content-type": "application/yaml"})  # fmt: skip
    assert r.status_code == 422
    assert "alias" in r.json()["detail"]
    with Session(engine) as db:
        assert db.scalar(select(StudyRow).where(StudyRow.name == "bomb")) is None
    # A few aliases in a sensible file are fine.
    d = st.load_definition_text(
        "name: anchors\nconsent: &c Consent text\ndescription: *c\n"
        "conditions: [{name: a, episodes: 1, params: &p {max_steps: 5}}, "
        "{name: b, episodes: 1, params: *p}]\n"
    )
    assert d.description == "Consent text" and d.conditions[1].params == {"max_steps": 5}


def test_yaml_size_and_alias_count_limits():
    big = "name: x\nconsent: '" + "y" * (st.MAX_DEFINITION_CHARS + 1) + "'\n"
    with pytest.raises(st.DefinitionError, match="too large"):
        st.load_definition_text(big)
    many = "a: &a 1\nb: [" + ", ".join(["*a"] * (st.MAX_YAML_ALIASES + 1)) + "]\n"
    with pytest.raises(st.DefinitionError, match="aliases"):
        st.load_definition_text(many)
    with pytest.raises(st.DefinitionError, match="recursive"):
        st.load_definition_text("a: &a [*a]\n")


@pytest.mark.parametrize(
    ("task_params", "message"),
    [
        ({"start_noise": "big"}, "start_noise: must be a finite number"),
        ({"start_noise": True}, "start_noise: must be a finite number"),
        ({"max_steps": 1.5}, "max_steps: must be an integer"),
        ({"bogus": 1.0}, "has no parameter 'bogus'"),
        ([1, 2], "must be a mapping"),
    ],
)
def test_task_params_are_type_checked(task_params, message):
    data = {
        "name": "x",
        "consent": "ok",
        "conditions": [{"name": "a", "episodes": 1, "params": {"task_params": task_params}}],
    }
    with pytest.raises(st.DefinitionError, match=message):  # fmt: skip
        st.parse_definition(data)


def test_good_task_params_reach_the_session_config():
    data = {"name": "x", "consent": "ok", "conditions": [{"name": "a", "episodes": 1,
            "params": {"task_params": {"start_noise": 0.05, "max_steps": 100}}}]}  # fmt: skip
    c = st.parse_definition(data).conditions[0].session_config(3, sample_every=10)
    assert dict(c.task_params or {}) == {"start_noise": 0.05, "max_steps": 100}
