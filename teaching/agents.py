"""The paper's agents run headless over a block of independent runs in lock-step.

Each function takes a block of ``n_runs`` runs of one agent at one mistake probability and returns
per-rollout costs. The runs of a block share one random stream, seeded from the block's identity,
so a block gives identical results wherever and in whatever order it is run.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from coachlab.learners.agent import (
    ADVISED_AGENTS,
    AGENTS,
    PS_AGENTS,
    Plan,
    advised,
    after,
    is_taught,
    mean_policy,
    next_thetas,
    start,
)
from coachlab.learners.coach import Coach, CoachConfig
from coachlab.learners.credit import CreditAssigner
from coachlab.learners.features import RBFGrid
from coachlab.learners.hybrid import SequentialConfig, SimultaneousConfig
from coachlab.learners.robust import RobustConfig
from coachlab.learners.search import SearchConfig
from coachlab.learners.teacher import TeacherConfig
from coachlab.sims.base import FloatArray, Task
from coachlab.teaching.episodes import TeacherPolicy, TeacherRun, run_batch

__all__ = ["ADVISED_AGENTS", "AGENTS", "PS_AGENTS", "AgentConfig", "Curves", "run_agent"]


@dataclass(frozen=True)
class AgentConfig:
    """Everything an agent needs besides the task (all defaults from DESIGN.md's calibration)."""

    coach: CoachConfig = field(
        default_factory=lambda: CoachConfig(credit=CreditAssigner.immediate())
    )
    """COACH parameters; simulated teachers judge the current state, so credit the current step."""
    search: SearchConfig = field(default_factory=SearchConfig)
    """Policy-search parameters (the method is overridden by the agent name for PS agents)."""
    teacher: TeacherConfig = field(default_factory=TeacherConfig)
    """Simulated teacher (eta is set per block)."""
    sequential: SequentialConfig = field(default_factory=SequentialConfig)
    """When the Sequential hybrid hands over from COACH to PS."""
    simultaneous: SimultaneousConfig = field(default_factory=SimultaneousConfig)
    """Simultaneous hybrid (its low variance floor)."""
    robust: RobustConfig = field(default_factory=RobustConfig)
    """Robust hybrid: the race between its taught and its policy-search stream
    (learners/robust.py)."""
    advice_rollouts: int | None = None
    """Teacher advises only in the first this-many rollouts (Fig. 12: 5); None = always."""


@dataclass
class Curves:
    """Per-rollout results of a block.

    Attributes:
        cost: Executed rollout cost ``(n_runs, n_rollouts)`` (what the paper plots).
        policy_cost: Cost of the current mean policy without feedback ``(n_runs, n_rollouts)``,
            evaluated after every policy-search update (every M rollouts), NaN elsewhere.
        n_feedback: Steps with a correction per rollout ``(n_runs, n_rollouts)``.
    """

    cost: FloatArray
    policy_cost: FloatArray
    n_feedback: FloatArray

    @classmethod
    def empty(cls, n_runs: int, n_rollouts: int) -> Curves:
        """NaN-filled curves."""
        return cls(
            np.full((n_runs, n_rollouts), np.nan),
            np.full((n_runs, n_rollouts), np.nan),
            np.zeros((n_runs, n_rollouts)),
        )


Progress = Callable[[int], None]


def _no_progress(n: int) -> None:
    return None


def _evaluate(task: Task, grid: RBFGrid, theta: FloatArray, rng: np.random.Generator) -> FloatArray:
    return run_batch(task, grid, theta, rng=rng).costs


def plan_for(agent: str, config: AgentConfig) -> Plan:
    """The agent protocol's plan of ``agent`` under ``config``.

    Raises:
        ValueError: For an unknown agent name.
    """
    if agent in PS_AGENTS:
        return Plan(agent, search_for(agent, config.search))
    if agent == "sequential":
        return Plan(
            agent, config.sequential.search(config.search), config.sequential.n_coach_episodes
        )
    if agent == "simultaneous":
        return Plan(agent, config.simultaneous.search(config.search))
    if agent == "robust":
        taught = config.simultaneous.search(config.search)
        return Plan(
            agent, taught, robust=config.robust, ps_search=search_for("pibb-cma", config.search)
        )
    return Plan(agent, config.search)


def _teacher_run(
    config: AgentConfig,
    teacher: TeacherPolicy,
    eta: float,
    i_rollout: int,
    n_runs: int,
    rows: np.ndarray | None = None,
) -> TeacherRun:
    """The simulated teacher of rollout ``i_rollout``; it advises only where ``rows`` is True."""
    advising = config.advice_rollouts is None or i_rollout < config.advice_rollouts
    eps = float(config.teacher.epsilon(i_rollout)) if advising else 0.0
    eps_rows = np.full(n_runs, eps) if rows is None else np.where(rows, eps, 0.0)
    return TeacherRun(
        teacher,
        eps_rows,
        np.full(n_runs, eta),
        delay_steps=config.teacher.delay_steps,
    )


def run_agent(
    task: Task,
    agent: str,
    eta: float,
    n_runs: int,
    n_rollouts: int,
    *,
    config: AgentConfig,
    teacher: TeacherPolicy,
    rng: np.random.Generator,
    progress: Progress = _no_progress,
) -> Curves:
    """Run one agent for a block of runs through the agent protocol and return its curves.

    Taught rollouts run one per run with COACH and the simulated teacher; a policy-search
    iteration runs its M samples of every run in one batch. The mean policy is evaluated (without
    feedback) after every policy-search update, and every M rollouts while COACH teaches.

    Raises:
        ValueError: For an unknown agent name.
    """
    if agent not in AGENTS:
        raise ValueError(f"unknown agent {agent!r}; known agents: {', '.join(AGENTS)}")
    plan = plan_for(agent, config)
    grid = RBFGrid.for_task(task.spec)
    n_features, n_action = grid.n_features, task.spec.n_action
    shape = (n_features, n_action)
    low, high = task.spec.action_bounds
    out = Curves.empty(n_runs, n_rollouts)
    state = start(plan, np.zeros((n_runs, n_features * n_action)), rng)
    coach = Coach(config.coach, np.zeros((n_runs, *shape)), low, high)
    m = config.search.n_samples
    i = 0
    while i < n_rollouts:
        thetas = next_thetas(state)
        n_runs_k = thetas.shape[1]
        taught = is_taught(state)
        if taught:
            coach.theta[:] = thetas[:, 0, :].reshape(n_runs, *shape)
            run = _teacher_run(config, teacher, eta, i, n_runs, advised(state))
            batch = run_batch(task, grid, coach.theta, rng=rng, coach=coach, teacher=run)
            ends = coach.theta.reshape(n_runs, 1, -1).copy()
        else:
            flat = thetas.reshape(n_runs * n_runs_k, *shape)
            batch = run_batch(task, grid, flat, rng=rng)
            ends = thetas
        costs = batch.costs.reshape(n_runs, n_runs_k)
        take = min(n_runs_k, n_rollouts - i)
        out.cost[:, i : i + take] = costs[:, :take]
        if taught:
            out.n_feedback[:, i] = batch.n_feedback
        n_updates = state.n_updates
        state = after(plan, state, thetas, ends, costs, rng=rng)
        last = i + take - 1
        if state.n_updates > n_updates:
            mean = mean_policy(state).reshape(n_runs, *shape)
            out.policy_cost[:, last] = _evaluate(task, grid, mean, rng)
        elif taught and plan.agent not in ("simultaneous", "robust") and (last + 1) % m == 0:
            out.policy_cost[:, last] = _evaluate(task, grid, coach.theta, rng)
        i += take
        progress(take * n_runs)
    return out


def search_for(agent: str, search: SearchConfig) -> SearchConfig:
    """The search config a pure-PS agent runs with.

    ``search`` (the hybrids' config) is used as it is when it already names this method;
    otherwise its shared fields carry over and the method-specific covariance settings take
    the method's own defaults (CEM: plain eq. 3).
    """
    if search.method == agent:
        return search
    shared = ("n_samples", "n_elite", "eliteness", "sigma0", "decay", "full_covariance")
    return SearchConfig.for_method(agent, **{name: getattr(search, name) for name in shared})  # type: ignore[arg-type]
