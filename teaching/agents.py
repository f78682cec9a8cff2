"""The paper's agents run headless over a block of independent runs in lock-step.

Each function takes a block of ``n_runs`` runs of one agent at one mistake probability and returns
per-rollout costs. The runs of a block share one random stream, seeded from the block's identity,
so a block gives identical results wherever and in whatever order it is run.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from coachlab.learners.coach import Coach, CoachConfig
from coachlab.learners.credit import CreditAssigner
from coachlab.learners.features import RBFGrid
from coachlab.learners.hybrid import SequentialConfig, Simultaneous, SimultaneousConfig
from coachlab.learners.search import Gaussian, SearchConfig, ask, tell
from coachlab.learners.teacher import TeacherConfig
from coachlab.sims.base import FloatArray, Task
from coachlab.teaching.episodes import TeacherPolicy, TeacherRun, run_batch

#: Agents a block can run.
PS_AGENTS = ("cem", "pibb", "pibb-cma")
ADVISED_AGENTS = ("coach", "sequential", "simultaneous")
AGENTS = PS_AGENTS + ADVISED_AGENTS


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


def run_ps(
    task: Task,
    grid: RBFGrid,
    config: SearchConfig,
    mean0: FloatArray,
    n_rollouts: int,
    *,
    rng: np.random.Generator,
    out: Curves,
    offset: int = 0,
    progress: Progress = _no_progress,
) -> Gaussian:
    """Pure policy search from ``mean0`` ``(n_runs, n_params)``, from rollout ``offset`` on."""
    n_runs, n_params = mean0.shape
    n_features, n_action = grid.n_features, n_params // grid.n_features
    dist = Gaussian.isotropic(mean0, config.sigma0, full=config.full_covariance)
    m = config.n_samples
    i = offset
    while i < offset + n_rollouts:
        thetas = ask(dist, m, rng=rng)
        batch = run_batch(task, grid, thetas.reshape(n_runs * m, n_features, n_action), rng=rng)
        costs = batch.costs.reshape(n_runs, m)
        take = min(m, offset + n_rollouts - i)
        out.cost[:, i : i + take] = costs[:, :take]
        dist = tell(config, dist, thetas, costs)
        policy = _evaluate(task, grid, dist.mean.reshape(n_runs, n_features, n_action), rng)
        out.policy_cost[:, i + take - 1] = policy
        i += take
        progress(take * n_runs)
    return dist


def run_coach(
    task: Task,
    grid: RBFGrid,
    config: AgentConfig,
    teacher: TeacherPolicy,
    eta: float,
    coach: Coach,
    n_rollouts: int,
    *,
    rng: np.random.Generator,
    out: Curves,
    offset: int = 0,
    progress: Progress = _no_progress,
) -> None:
    """COACH with the simulated teacher for ``n_rollouts`` rollouts (updates ``coach`` in place)."""
    n_runs = coach.theta.shape[0]
    m = config.search.n_samples
    for i in range(offset, offset + n_rollouts):
        run = _teacher_run(config, teacher, eta, i, n_runs)
        batch = run_batch(task, grid, coach.theta, rng=rng, coach=coach, teacher=run)
        out.cost[:, i] = batch.costs
        out.n_feedback[:, i] = batch.n_feedback
        if (i + 1) % m == 0:
            out.policy_cost[:, i] = _evaluate(task, grid, coach.theta, rng)
        progress(n_runs)


def _teacher_run(
    config: AgentConfig, teacher: TeacherPolicy, eta: float, i_rollout: int, n_runs: int
) -> TeacherRun:
    advising = config.advice_rollouts is None or i_rollout < config.advice_rollouts
    eps = float(config.teacher.epsilon(i_rollout)) if advising else 0.0
    return TeacherRun(
        teacher,
        np.full(n_runs, eps),
        np.full(n_runs, eta),
        delay_steps=config.teacher.delay_steps,
    )


def run_simultaneous(
    task: Task,
    grid: RBFGrid,
    config: AgentConfig,
    teacher: TeacherPolicy,
    eta: float,
    n_runs: int,
    n_rollouts: int,
    *,
    rng: np.random.Generator,
    out: Curves,
    progress: Progress = _no_progress,
) -> None:
    """Simultaneous COACH+PS (paper Algorithm 4) with the simulated teacher."""
    n_features, n_action = grid.n_features, task.spec.n_action
    low, high = task.spec.action_bounds
    search = config.simultaneous.search(config.search)
    dist = Gaussian.isotropic(
        np.zeros((n_runs, n_features * n_action)), search.sigma0, full=search.full_covariance
    )
    hybrid = Simultaneous(search, dist)
    theta = hybrid.first()
    coach = Coach(config.coach, theta.reshape(n_runs, n_features, n_action), low, high)
    for i in range(n_rollouts):
        start = theta.copy()
        coach.theta[:] = start.reshape(n_runs, n_features, n_action)
        run = _teacher_run(config, teacher, eta, i, n_runs)
        batch = run_batch(task, grid, coach.theta, rng=rng, coach=coach, teacher=run)
        out.cost[:, i] = batch.costs
        out.n_feedback[:, i] = batch.n_feedback
        n_updates = hybrid.n_updates
        theta = hybrid.after_rollout(start, coach.theta.reshape(n_runs, -1), batch.costs, rng=rng)
        if hybrid.n_updates > n_updates:
            mean = hybrid.dist.mean.reshape(n_runs, n_features, n_action)
            out.policy_cost[:, i] = _evaluate(task, grid, mean, rng)
        progress(n_runs)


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
    """Run one agent for a block of runs and return its curves.

    Raises:
        ValueError: For an unknown agent name.
    """
    if agent not in AGENTS:
        raise ValueError(f"unknown agent {agent!r}; known agents: {', '.join(AGENTS)}")
    grid = RBFGrid.for_task(task.spec)
    n_features, n_action = grid.n_features, task.spec.n_action
    low, high = task.spec.action_bounds
    out = Curves.empty(n_runs, n_rollouts)
    zeros = np.zeros((n_runs, n_features * n_action))
    if agent in PS_AGENTS:
        search = search_for(agent, config.search)
        run_ps(task, grid, search, zeros, n_rollouts, rng=rng, out=out, progress=progress)
    elif agent == "coach":
        coach = Coach(config.coach, zeros.reshape(n_runs, n_features, n_action), low, high)
        run_coach(
            task, grid, config, teacher, eta, coach, n_rollouts, rng=rng, out=out, progress=progress
        )
    elif agent == "sequential":
        n_coach = min(config.sequential.n_coach_episodes, n_rollouts)
        coach = Coach(config.coach, zeros.reshape(n_runs, n_features, n_action), low, high)
        run_coach(
            task, grid, config, teacher, eta, coach, n_coach, rng=rng, out=out, progress=progress
        )
        search = config.sequential.search(config.search)
        run_ps(
            task,
            grid,
            search,
            coach.theta.reshape(n_runs, -1),
            n_rollouts - n_coach,
            rng=rng,
            out=out,
            offset=n_coach,
            progress=progress,
        )
    else:
        run_simultaneous(
            task,
            grid,
            config,
            teacher,
            eta,
            n_runs,
            n_rollouts,
            rng=rng,
            out=out,
            progress=progress,
        )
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
