"""Does a calibrated credit help? Headless COACH with a delayed simulated teacher, four credits.

``python -m coachlab.bench.credit_calibration --runs 50 --rollouts 50`` teaches the cart-pole
with the paper's simulated teacher (eq. 12-13) reacting a fixed 300 ms (15 steps) late and
credits its corrections with: the paper's uniform 0.2-0.6 s window (the default), the normal
N(0.30 s, 0.02 s) that a calibration of this teacher gives (median 0.30 s; spread 0, floored at
one step; :func:`coachlab.learners.delay.credit_for_delay`), the headless spec's uniform window
of +-10 steps about the delay, and immediate credit. It prints the mean executed cost of the
first and last 10 rollouts per credit and eta (lower is better; -5000 is perfect). The teacher's
delay has no jitter, which favours the narrow calibrated window more than a person would.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from coachlab.learners.coach import CoachConfig
from coachlab.learners.credit import CreditAssigner
from coachlab.learners.delay import credit_for_delay
from coachlab.learners.teacher import TeacherConfig
from coachlab.sims.registry import make
from coachlab.teaching.agents import AgentConfig, run_agent
from coachlab.teaching.teachers import load_teacher

#: The simulated teacher's reaction delay [steps] (300 ms at 50 Hz, the issue's human pace).
DELAY_STEPS = 15


def credits() -> dict[str, CreditAssigner]:
    """The credits compared, by name."""
    return {
        "uniform 0.2-0.6 s (default)": CreditAssigner.uniform(0.2, 0.6),
        "calibrated N(0.30, 0.02)": credit_for_delay(0.30, 0.0),
        "uniform 0.1-0.5 s (spec rule)": CreditAssigner.uniform(0.1, 0.5),
        "immediate": CreditAssigner.immediate(),
    }


def main(argv: list[str] | None = None) -> None:
    """Run the comparison and print one line per (eta, credit)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=50)
    parser.add_argument("--rollouts", type=int, default=50)
    parser.add_argument("--seed", type=int, default=2026)
    args = parser.parse_args(argv)
    task = make("cartpole")
    teacher, _ = load_teacher("cartpole", "auto")
    for eta in (0.0, 0.2):
        for name, credit in credits().items():
            config = AgentConfig(
                coach=CoachConfig(credit=credit), teacher=TeacherConfig(delay_steps=DELAY_STEPS)
            )
            start = time.perf_counter()
            curves = run_agent(
                task, "coach", eta, args.runs, args.rollouts, config=config, teacher=teacher,
                rng=np.random.default_rng(args.seed),
            )  # fmt: skip
            first, last = curves.cost[:, :10].mean(), curves.cost[:, -10:].mean()
            print(
                f"eta={eta} {name:30s} rollouts 1-10 {first:8.1f}  last 10 {last:8.1f}  "
                f"({time.perf_counter() - start:.0f} s)",
                flush=True,
            )


if __name__ == "__main__":
    main()
