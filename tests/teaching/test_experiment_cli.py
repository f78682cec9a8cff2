"""End-to-end runs of `coachlab experiment` / `coachlab plot` with tiny budgets."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from coachlab.cli import main

AGENTS = "cem,pibb,pibb-cma,coach,sequential,simultaneous,teacher"


def _read(path: Path) -> list[dict[str, str]]:
    with path.open() as fh:
        return list(csv.DictReader(fh))


def _mean_cost(rows, agent, first, last):
    values = [
        float(r["cost"]) for r in rows if r["agent"] == agent and first <= int(r["rollout"]) < last
    ]
    return float(np.mean(values))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny")
    argv = [
        "experiment",
        "cartpole",
        "--agents",
        AGENTS,
        "--eta",
        "0,0.2",
        "--runs",
        "3",
        "--rollouts",
        "40",
        "--coach-episodes",
        "10",
        "--out",
        str(out),
        "--jobs",
        "1",
        "--no-progress",
    ]
    assert main(argv) == 0
    return out


def test_outputs_exist_and_are_complete(tiny):
    rows = _read(tiny / "curves.csv")
    assert set(rows[0]) >= {"agent", "eta", "run", "rollout", "cost"}
    agents = {r["agent"] for r in rows}
    assert agents == set(AGENTS.split(",")) - {"teacher"}
    # 6 agents x 2 etas x 3 runs x 40 rollouts
    assert len(rows) == 6 * 2 * 3 * 40
    summary = json.loads((tiny / "summary.json").read_text())
    assert summary["spec"]["seed"] == 0 and summary["coachlab_version"]
    assert summary["teacher_cost"] < -1000
    assert "threshold" in summary["results"]["0"]
    assert (tiny / "curves_eta0.png").stat().st_size > 10_000


@pytest.mark.parametrize("agent", ["pibb", "pibb-cma", "coach", "simultaneous"])
def test_costs_improve(tiny, agent):
    rows = [r for r in _read(tiny / "curves.csv") if r["eta"] == "0"]
    assert _mean_cost(rows, agent, 30, 40) < _mean_cost(rows, agent, 0, 10) - 20


def test_same_seed_same_curves_with_one_or_two_jobs(tmp_path):
    outs = []
    for jobs in (1, 2):
        out = tmp_path / f"j{jobs}"
        argv = [
            "experiment",
            "cartpole",
            "--agents",
            "pibb-cma,coach",
            "--runs",
            "4",
            "--block-runs",
            "2",
            "--rollouts",
            "20",
            "--out",
            str(out),
            "--jobs",
            str(jobs),
            "--no-progress",
        ]
        assert main(argv) == 0
        outs.append((out / "curves.csv").read_bytes())
    assert outs[0] == outs[1]


def test_resume_after_kill_matches_uninterrupted(tmp_path):
    args = [
        "experiment",
        "cartpole",
        "--agents",
        "pibb,coach",
        "--runs",
        "4",
        "--block-runs",
        "1",
        "--rollouts",
        "30",
        "--jobs",
        "1",
        "--no-progress",
    ]
    full = tmp_path / "full"
    assert main([*args, "--out", str(full)]) == 0

    part = tmp_path / "part"
    cmd = [sys.executable, "-m", "coachlab.cli", *args, "--out", str(part)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if len(list(part.glob("parts/*/*.npz"))) >= 2:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    n_done = len(list(part.glob("parts/*/*.npz")))
    assert 2 <= n_done < 8, "the kill should land mid-experiment"
    assert not (part / "curves.csv").exists()
    assert main([*args, "--out", str(part)]) == 0
    assert (part / "curves.csv").read_bytes() == (full / "curves.csv").read_bytes()


def _taught_blocks(out: Path, runs: int) -> np.ndarray:
    """``(runs, 3)`` whether each robust run got a correction in each of its first 3 blocks."""
    fed = np.zeros((runs, 30))
    for r in _read(out / "curves.csv"):
        if r["agent"] == "robust" and int(r["rollout"]) < 30:  # run and rollout count from 0
            fed[int(r["run"]), int(r["rollout"])] = float(r["n_feedback"])
    return fed.reshape(runs, 3, 10).sum(axis=2) > 0


def test_robust_sure_sets_the_blocks_every_robust_run_is_taught(tmp_path):
    # At eta = 0.4 a flat pupil's trend slope is negative in about half the runs, so with one
    # sure block some run hands its second block to policy search (no corrections there); with
    # --robust-sure 3 every run is taught in blocks 1-3 (epsilon >= 0.6 x 0.95^29 = 0.13 per
    # step: a taught rollout of hundreds of steps has corrections). Policy search is the same.
    runs = 6
    taught = {}
    for sure in (1, 3):
        out = tmp_path / f"sure{sure}"
        argv = ["experiment", "cartpole", "--agents", "pibb-cma,robust", "--eta", "0.4"]
        argv += ["--runs", str(runs), "--rollouts", "30", "--robust-sure", str(sure)]
        assert main([*argv, "--out", str(out), "--jobs", "1", "--no-progress"]) == 0
        taught[sure] = _taught_blocks(out, runs)
        assert json.loads((out / "summary.json").read_text())["spec"]["robust_sure"] == sure
    assert taught[3].all()
    assert taught[1][:, 0].all() and not taught[1][:, 1].all()


def test_plot_redraws_and_overlays(tiny, tmp_path):
    assert main(["plot", str(tiny), str(tiny), "--out", str(tmp_path)]) == 0
    assert (tmp_path / "curves_eta0.2.png").exists()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["experiment", "nosuchtask", "--out", "{tmp}"], "unknown task"),
        (["experiment", "cartpole", "--agents", "coach,magic", "--out", "{tmp}"], "unknown agent"),
        (["experiment", "--preset", "fig99", "--out", "{tmp}"], "unknown preset"),
        (["experiment", "cartpole", "--eta", "1.5", "--out", "{tmp}"], "eta"),
        (["experiment", "cartpole", "--eta", "x", "--out", "{tmp}"], "comma-separated"),
        (
            ["experiment", "cartpole", "--runs", "0", "--out", "{tmp}"],
            "runs must be in [1, 1000000]",
        ),
        (["experiment", "cartpole", "--rollouts", "-3", "--out", "{tmp}"], "rollouts must be"),
        (["experiment", "cartpole", "--teacher", "magic", "--out", "{tmp}"], "unknown teacher"),
        (["experiment", "cartpole", "--preset", "fig5", "--out", "{tmp}"], "not both"),
        (["experiment", "cartpole", "--address", "auto", "--out", "{tmp}"], "executor ray"),
        (
            ["experiment", "cartpole", "--robust-sure", "4", "--out", "{tmp}"],
            "robust_sure must be in [1, 3]",
        ),
        (["experiment", "cartpole", "--out", "/proc/forbidden/out"], "cannot write"),
        (["plot", "{tmp}"], "no curves.csv"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(argv, message, tmp_path):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    proc = subprocess.run(
        [sys.executable, "-m", "coachlab.cli", *argv],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONWARNINGS": "ignore"},
        timeout=60,
    )
    assert proc.returncode == 2
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_the_options_table_in_the_docs_is_current():
    from coachlab.commands.experiment import options_table

    doc = (Path(__file__).parents[2] / "docs" / "api.md").read_text()
    assert options_table() in doc, "docs/api.md: paste coachlab.commands.experiment.options_table()"
