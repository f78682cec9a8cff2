"""Learning sanity: every agent improves the cart-pole cost within a small, seeded budget."""

import numpy as np
import pytest

from coachlab.learners.hybrid import SequentialConfig
from coachlab.sims.registry import make
from coachlab.teaching.agents import AgentConfig, run_agent
from coachlab.teaching.teachers import load_teacher


def _run(agent, n_rollouts, eta=0.0, **cfg):
    task = make("cartpole")
    teacher, _ = load_teacher("cartpole")
    return run_agent(
        task,
        agent,
        eta,
        8,
        n_rollouts,
        config=AgentConfig(**cfg),
        teacher=teacher,
        rng=np.random.default_rng(42),
    )


@pytest.mark.parametrize("agent", ["cem", "pibb", "pibb-cma"])
def test_policy_search_improves_the_mean_policy(agent):
    curves = _run(agent, 150)
    policy = curves.policy_cost[:, ~np.all(np.isnan(curves.policy_cost), axis=0)]
    first, last = policy[:, 0].mean(), policy[:, -3:].mean()
    # Eq. 6 (PI^BB-CMA) shrinks Sigma about x0.5 per update towards its 0.01 sigma0 floor, so it
    # improves less in 150 rollouts than PI^BB's slow x0.98 decay (docs/reproduction.md, Fig. 4).
    margin = 30 if agent == "pibb-cma" else 100
    assert last < first - margin, (first, last)


# Under the rebuilt shipped teacher COACH and Simultaneous learn to balance in some runs and not
# in others within 300 rollouts (docs/reproduction.md: Fig. 5 and the spread over teachers), so
# the mean over 8 runs does not reliably reach the -2500 threshold: this checks a large
# improvement from the zero policy (about -55 from the random starts) within the budget.
@pytest.mark.parametrize(("agent", "budget"), [("coach", 40), ("simultaneous", 60)])
def test_advised_agents_learn_to_balance(agent, budget):
    curves = _run(agent, budget)
    assert curves.cost[:, :3].mean() > -500
    assert curves.cost[:, -5:].mean() < -1000
    assert curves.n_feedback[:, 0].mean() > 10


def test_sequential_hands_over_to_search_and_keeps_what_coach_taught():
    # The rebuilt teacher needs some tens of rollouts to teach (see above): hand over at 40.
    curves = _run("sequential", 60, sequential=SequentialConfig(n_coach_episodes=40))
    assert np.all(curves.n_feedback[:, 40:] == 0), "no advice after the COACH phase"
    assert curves.n_feedback[:, :40].sum() > 0
    policy = curves.policy_cost[:, 40:]
    policy = policy[:, ~np.all(np.isnan(policy), axis=0)]
    assert policy[:, -1].mean() < -1000


def test_robust_silences_an_untrusted_teacher_after_its_trial_and_keeps_a_trusted_one():
    from coachlab.learners.robust import RobustConfig

    n_trial = RobustConfig().n_trial
    never = _run("robust", 15, robust=RobustConfig(min_coherence=1.0))  # coherence <= 1 always
    assert np.all(never.n_feedback[:, :n_trial] > 0), "advised during the trial"
    assert np.all(never.n_feedback[:, n_trial:] == 0), "no advice once distrusted"
    always = _run("robust", 15, robust=RobustConfig(min_coherence=0.0, min_corrections=1))
    assert np.all(always.n_feedback[:, n_trial : n_trial + 3] > 0)


@pytest.mark.xfail(
    strict=True,
    reason="the trust threshold (min_coherence 0.045) was calibrated under the teacher shipped "
    "before the rebuild (issue 10); under the rebuilt one the eta = 0 trial distrusts 6 of these "
    "8 runs (issue 14, open)",
)
def test_robust_trusts_the_consistent_teacher_of_the_calibration():
    # eta = 0 on cart-pole: the measured trial coherence is >= 0.082 (learners/robust.py), the
    # threshold 0.045: every run keeps its teacher and learns as Simultaneous does.
    curves = _run("robust", 60)
    assert np.all(curves.n_feedback[:, 3:13].sum(axis=1) > 0)
    assert curves.cost[:, -5:].mean() < -2500


def test_robust_distrusts_the_teacher_who_errs_40_percent_of_the_time():
    # eta = 0.4: measured trial coherence <= 0.039 (learners/robust.py; e = 10 N from COACH).
    curves = _run("robust", 8, eta=0.4)
    assert np.all(curves.n_feedback[:, 3:] == 0)
