"""``coachlab study``: validation errors point at the field; create, invite, list, export."""

from __future__ import annotations

import zipfile

from coachlab.cli import main
from coachlab.storage.export import manifest_of

GOOD = """name: cli-study
consent: I agree.
conditions:
  - {name: a, agent: coach, episodes: 3}
  - {name: b, agent: sequential, episodes: 3, params: {n_coach_episodes: 1}}
  - {name: c, agent: simultaneous, minutes: 2}
"""


def test_study_cli_round_trip(tmp_path, capsys):
    db = str(tmp_path / "c.db")
    bad = tmp_path / "bad.yaml"
    bad.write_text(GOOD.replace("minutes: 2", "minutes: -1").replace("name: b", "name: a"))
    assert main(["study", "--db", db, "validate", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "conditions[2].minutes (line 6): Input should be greater than 0" in err
    bad.write_text(GOOD.replace("name: b", "name: a"))
    assert main(["study", "--db", db, "create", str(bad)]) == 2
    assert "duplicate condition names: a" in capsys.readouterr().err
    assert main(["study", "--db", db, "create", str(tmp_path / "missing.yaml")]) == 2
    assert "no such file" in capsys.readouterr().err
    good = tmp_path / "good.yaml"
    good.write_text(GOOD)
    assert main(["study", "--db", db, "create", str(good)]) == 0
    assert "created study 'cli-study'" in capsys.readouterr().out
    assert main(["study", "--db", db, "create", str(good)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(["study", "--db", db, "invite", "cli-study", "-n", "6"]) == 0
    lines = [x for x in capsys.readouterr().out.splitlines() if not x.startswith("#")]
    orders = [line.split("\t")[1] for line in lines]
    # Three conditions: a Williams design of 6 rows, each condition once per position per block.
    for block in (orders[:3], orders[3:]):
        for position in range(3):
            assert sorted(o.split(" > ")[position] for o in block) == ["a", "b", "c"]
    assert all("/p/" in line for line in lines)
    assert main(["study", "--db", db, "list"]) == 0
    assert "6 participants  cli-study" in capsys.readouterr().out
    out = tmp_path / "x.zip"
    assert main(["study", "--db", db, "export", "cli-study", "-o", str(out)]) == 0
    manifest = manifest_of(str(out))
    assert manifest["row_counts"]["assignments"] == 6
    assert {n.split("/")[0] for n in zipfile.ZipFile(out).namelist()} == {manifest["folder"]}
    assert main(["study", "--db", db, "export", "nope"]) == 2
    assert "no study 'nope'" in capsys.readouterr().err
    # --db after the action works too.
    second = tmp_path / "second.yaml"
    second.write_text(GOOD.replace("cli-study", "cli-second") + RECRUITMENT)
    assert main(["study", "create", str(second), "--db", db]) == 0
    assert "created study 'cli-second'" in capsys.readouterr().out
    assert main(["study", "list", "--db", db]) == 0
    assert "cli-second" in capsys.readouterr().out
    assert main(["study", "link", "cli-second", "--db", db, "--base-url", "https://x.org"]) == 0
    link = capsys.readouterr().out.strip()
    assert link.startswith("https://x.org/s/") and link.endswith(
        "?PROLIFIC_PID={{%PROLIFIC_PID%}}&STUDY_ID={{%STUDY_ID%}}&SESSION_ID={{%SESSION_ID%}}"
    )
    assert main(["study", "link", "cli-study", "--db", db]) == 2


RECRUITMENT = """recruitment:
  completion_url: https://app.prolific.com/submissions/complete?cc={code}
"""


PENDULUM = """name: pend-study
consent: I agree.
conditions:
  - {name: taught, task: pendulum, agent: coach, minutes: 3}
  - {name: fixed, task: pendulum, agent: coach, minutes: 3, params: {immediate_credit: true}}
  - {name: driven, task: pendulum, mode: teleop, minutes: 3}
  - {name: cart, task: cartpole, agent: coach, minutes: 3}
"""


def test_a_pendulum_condition_on_the_default_credit_is_warned_about(tmp_path, capsys):
    path = tmp_path / "pend.yaml"
    path.write_text(PENDULUM)
    assert main(["study", "--db", str(tmp_path / "p.db"), "validate", str(path)]) == 0
    warnings = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    # Only the taught pendulum condition on the default window: the one with its own credit,
    # the tele-operated one and the cart-pole are fine.
    assert len(warnings) == 1 and "condition 'taught' (pendulum)" in warnings[0]
    assert "practice.calibration" in warnings[0]
    calibrated = PENDULUM.replace(
        "conditions:", "practice: {task: pendulum, episodes: 1, calibration: {}}\nconditions:"
    )
    path.write_text(calibrated)
    assert main(["study", "--db", str(tmp_path / "p.db"), "create", str(path)]) == 0
    assert "warning" not in capsys.readouterr().err
    # A calibration that only measures (apply: false) leaves the default credit: warned again.
    path.write_text(calibrated.replace("calibration: {}", "calibration: {apply: false}"))
    assert main(["study", "--db", str(tmp_path / "p.db"), "validate", str(path)]) == 0
    assert "condition 'taught' (pendulum)" in capsys.readouterr().err
