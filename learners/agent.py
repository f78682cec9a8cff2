"""One protocol for the paper's six agents: pure state, and the next state after rollouts.

COACH, CEM, PI^BB, PI^BB-CMA, Sequential COACH+PS and Simultaneous COACH+PS (Algorithm 4) are
each a :class:`Plan` (which agent, with which search config) and an immutable
:class:`AgentState` for ``n_runs`` runs in lock-step. A caller asks :func:`next_thetas` for the
weights of the next rollouts, runs them (with COACH corrections inside the rollouts where
:func:`is_taught` says so), and gets the next state from :func:`after`. The live teaching session
(one run, one rollout at a time) and the headless runner (many runs; a PS iteration's M samples in
one batch) both drive the agents through these functions and nothing else.

Nothing here mutates its inputs; COACH's own state (psi, the credit history) lives with the
rollouts, which only hand back the corrected weights theta'.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from coachlab.learners.robust import (
    PS,
    TAUGHT,
    BoolArray,
    Race,
    RobustConfig,
    fresh,
    record,
    schedule,
)
from coachlab.learners.search import Gaussian, SearchConfig, ask, tell
from coachlab.sims.base import FloatArray

#: Pure policy-search agents (no teacher).
PS_AGENTS = ("cem", "pibb", "pibb-cma")
#: Agents that learn from corrections.
ADVISED_AGENTS = ("coach", "sequential", "simultaneous", "robust")
#: Every agent.
AGENTS = PS_AGENTS + ADVISED_AGENTS

Phase = Literal["coach", "ps", "simultaneous", "robust"]


@dataclass(frozen=True)
class Plan:
    """Which agent, and the search config its policy-search updates use.

    Attributes:
        agent: One of :data:`AGENTS`.
        search: The search config of its PS updates (PS agents; Sequential's PS phase;
            Simultaneous); unused by COACH.
        n_coach: Sequential: COACH rollouts before policy search takes over.
        robust: The robust hybrid's race (:mod:`coachlab.learners.robust`); its taught stream
            updates with ``search``.
        ps_search: The robust hybrid's pure policy-search stream's config (None: ``search``).
    """

    agent: str
    search: SearchConfig
    n_coach: int = 0
    robust: RobustConfig = RobustConfig()
    ps_search: SearchConfig | None = None

    def __post_init__(self) -> None:
        if self.agent not in AGENTS:
            raise ValueError(f"unknown agent {self.agent!r}; known agents: {', '.join(AGENTS)}")
        if self.n_coach < 0:
            raise ValueError(f"n_coach must be >= 0, got {self.n_coach}")
        ps = self.ps_search
        if ps is not None and ps.n_samples != self.search.n_samples:
            raise ValueError(
                f"both streams' iterations are one block: M = {ps.n_samples} and "
                f"{self.search.n_samples} differ"
            )

    @property
    def race_search(self) -> SearchConfig:
        """The robust hybrid's PS stream's config."""
        return self.search if self.ps_search is None else self.ps_search


@dataclass(frozen=True)
class AgentState:
    """Where a batch of runs of one agent stands (immutable).

    Attributes:
        phase: "coach" (COACH rollouts), "ps" (policy search samples), "simultaneous" or
            "robust".
        theta: ``(n_runs, n_params)`` weights of the next rollout (coach, simultaneous, robust).
        dist: The search distribution (ps and simultaneous), else None.
        samples: ``(n_runs, M, n_params)`` the PS iteration's samples (ps), else None.
        done: ``(n_runs, m, n_params)`` weights the iteration's rollouts ended with so far.
        costs: ``(n_runs, m)`` their costs.
        n_rollouts: Rollouts so far.
        n_updates: Policy-search updates so far.
        race: Robust hybrid: the PS stream and the race between the streams
            (:class:`coachlab.learners.robust.Race`); ``dist`` and ``theta`` are the taught
            stream's. None for the other agents.
    """

    phase: Phase
    theta: FloatArray
    dist: Gaussian | None
    samples: FloatArray | None
    done: FloatArray
    costs: FloatArray
    n_rollouts: int = 0
    n_updates: int = 0
    race: Race | None = None


def _empty(n_runs: int, n_params: int) -> tuple[FloatArray, FloatArray]:
    return np.zeros((n_runs, 0, n_params)), np.zeros((n_runs, 0))


def _search_from(plan: Plan, mean: FloatArray, rng: np.random.Generator) -> AgentState:
    search = plan.search
    dist = Gaussian.isotropic(mean, search.sigma0, full=search.full_covariance)
    done, costs = _empty(*mean.shape)
    samples = ask(dist, search.n_samples, rng=rng)
    return AgentState("ps", dist.mean, dist, samples, done, costs)


def start(plan: Plan, theta0: FloatArray, rng: np.random.Generator) -> AgentState:
    """The state before the first rollout, from weights ``theta0`` ``(n_runs, n_params)``."""
    theta0 = np.array(theta0, dtype=np.float64)
    done, costs = _empty(*theta0.shape)
    if plan.agent == "coach" or (plan.agent == "sequential" and plan.n_coach > 0):
        return AgentState("coach", theta0, None, None, done, costs)
    if plan.agent == "simultaneous":
        search = plan.search
        dist = Gaussian.isotropic(theta0, search.sigma0, full=search.full_covariance)
        return AgentState("simultaneous", dist.mean.copy(), dist, None, done, costs)
    if plan.agent == "robust":
        return _start_race(plan, theta0, rng)
    return _search_from(plan, theta0, rng)


def is_taught(state: AgentState) -> bool:
    """Whether the next rollouts take corrections (COACH runs inside them)."""
    return state.phase != "ps"


def advised(state: AgentState) -> BoolArray:
    """Which runs take corrections in the next rollouts ``(n_runs,)``.

    All runs while :func:`is_taught`, except the robust hybrid's runs whose block is the pure
    policy-search stream's.
    """
    n_runs = state.theta.shape[0]
    if state.race is not None:
        return state.race.taught.copy()
    return np.full(n_runs, is_taught(state))


def next_thetas(state: AgentState) -> FloatArray:
    """Weights of the next rollouts ``(n_runs, k, n_params)``.

    k = 1 while taught; in policy search, the iteration's samples not yet run (a caller may run
    them one at a time: pass the first back to :func:`after`).
    """
    if state.phase == "ps":
        assert state.samples is not None
        return state.samples[:, state.costs.shape[1] :, :]
    return state.theta[:, None, :]


def after(
    plan: Plan,
    state: AgentState,
    theta_start: FloatArray,
    theta_end: FloatArray,
    costs: FloatArray,
    *,
    rng: np.random.Generator,
) -> AgentState:
    """The state after rollouts ran (the first k of :func:`next_thetas`).

    Args:
        plan: The agent.
        state: The state the rollouts started from.
        theta_start: ``(n_runs, k, n_params)`` weights they started with.
        theta_end: ``(n_runs, k, n_params)`` weights they ended with (COACH's theta').
        costs: ``(n_runs, k)`` their episode costs.
        rng: Source of new policy-search samples.
    """
    if state.phase == "robust":
        for j in range(costs.shape[1]):  # its next weights depend on every rollout's end
            one = slice(j, j + 1)
            state = _after_robust(
                plan, state, theta_start[:, one], theta_end[:, one], costs[:, one], rng=rng
            )
        return state
    k = costs.shape[1]
    n_rollouts = state.n_rollouts + k
    if state.phase == "coach":
        theta = np.array(theta_end[:, -1, :])
        if plan.agent == "sequential" and n_rollouts >= plan.n_coach:
            return replace(_search_from(plan, theta, rng), n_rollouts=n_rollouts)
        return replace(state, theta=theta, n_rollouts=n_rollouts)
    done = np.concatenate([state.done, theta_end], axis=1)
    all_costs = np.concatenate([state.costs, costs], axis=1)
    search, dist = plan.search, state.dist
    assert dist is not None
    full = all_costs.shape[1] == search.n_samples
    if state.phase == "ps":
        if not full:
            return replace(state, done=done, costs=all_costs, n_rollouts=n_rollouts)
        assert state.samples is not None
        new = tell(search, dist, state.samples, all_costs)
        empty_done, empty_costs = _empty(*new.mean.shape)
        samples = ask(new, search.n_samples, rng=rng)
        return AgentState(
            "ps", new.mean, new, samples, empty_done, empty_costs, n_rollouts, state.n_updates + 1
        )
    # Simultaneous (Algorithm 4): M rollouts per iteration, then the PS update on (theta', cost).
    if full:
        new = tell(search, dist, done, all_costs)
        empty_done, empty_costs = _empty(*new.mean.shape)
        return AgentState(
            "simultaneous",
            new.mean.copy(),
            new,
            None,
            empty_done,
            empty_costs,
            n_rollouts,
            state.n_updates + 1,
        )
    # A corrected rollout hands theta' on (line 6); an uncorrected one is followed by a fresh
    # sample of N(theta_k, Sigma_k) (line 8).
    end = theta_end[:, -1, :]
    corrected = np.any(end != theta_start[:, -1, :], axis=1)
    fresh = ask(dist, 1, rng=rng)[:, 0, :]
    theta = np.where(corrected[:, None], end, fresh)
    return replace(state, theta=theta, done=done, costs=all_costs, n_rollouts=n_rollouts)


def _start_race(plan: Plan, theta0: FloatArray, rng: np.random.Generator) -> AgentState:
    """Both streams at the start weights; the first block is the taught stream's."""
    search, ps_search = plan.search, plan.race_search
    n_runs = theta0.shape[0]
    dist = Gaussian.isotropic(theta0, search.sigma0, full=search.full_covariance)
    ps = Gaussian.isotropic(theta0, ps_search.sigma0, full=ps_search.full_covariance)
    last, idle, count, trend = fresh(n_runs, search.n_samples)
    taught = schedule(plan.robust, last, idle, count, trend)
    race = Race(taught, ps, ask(ps, search.n_samples, rng=rng), last, idle, count, trend)
    done, costs = _empty(*theta0.shape)
    theta = np.where(taught[:, None], dist.mean, race.ps_samples[:, 0, :])
    return AgentState("robust", theta, dist, None, done, costs, race=race)


def _after_robust(
    plan: Plan,
    state: AgentState,
    theta_start: FloatArray,
    theta_end: FloatArray,
    costs: FloatArray,
    *,
    rng: np.random.Generator,
) -> AgentState:
    """The robust hybrid's step after one rollout per run (learners/robust.py).

    A run whose block is the taught stream's follows Alg. 4 (lines 6 and 8: theta' handed on, or a
    fresh sample of N(theta_k, Sigma_k)); one whose block is P's runs the PS stream's samples in
    order and keeps them (never a theta'). When the block is full each run updates its block's
    stream on the block's (weights, cost) pairs, and :func:`coachlab.learners.robust.schedule`
    picks the stream of its next block. Random numbers are drawn the same way for every run
    whatever its stream (a fresh sample per rollout, the PS stream's M samples per block), so a
    run's stream never shifts another run's random numbers.
    """
    race, dist = state.race, state.dist
    assert race is not None and dist is not None
    search = plan.search
    n_rollouts = state.n_rollouts + costs.shape[1]
    taught = race.taught
    kept_end = np.where(taught[:, None, None], theta_end, theta_start)
    done = np.concatenate([state.done, kept_end], axis=1)
    all_costs = np.concatenate([state.costs, costs], axis=1)
    m = all_costs.shape[1]
    if m < search.n_samples:
        end = theta_end[:, -1, :]
        handed_on = np.any(end != theta_start[:, -1, :], axis=1)
        fresh = ask(dist, 1, rng=rng)[:, 0, :]
        chained = np.where(handed_on[:, None], end, fresh)
        theta = np.where(taught[:, None], chained, race.ps_samples[:, m, :])
        return replace(state, theta=theta, done=done, costs=all_costs, n_rollouts=n_rollouts)
    new_t = tell(search, dist, done, all_costs)
    new_p = tell(plan.race_search, race.ps, done, all_costs)
    dist = _rows_of(taught, new_t, dist)
    ps = _rows_of(taught, race.ps, new_p)
    last, idle, count, trend = record(
        race.last, race.idle, race.count, race.trend, taught, all_costs
    )
    nxt = schedule(plan.robust, last, idle, count, trend)
    samples = ask(ps, search.n_samples, rng=rng)
    theta = np.where(nxt[:, None], dist.mean, samples[:, 0, :])
    empty_done, empty_costs = _empty(*dist.mean.shape)
    return AgentState(
        "robust",
        theta,
        dist,
        None,
        empty_done,
        empty_costs,
        n_rollouts,
        state.n_updates + 1,
        race=Race(nxt, ps, samples, last, idle, count, trend),
    )


def _rows_of(rows: BoolArray, where_true: Gaussian, where_false: Gaussian) -> Gaussian:
    """Per run, the distribution of ``where_true`` where ``rows`` else that of ``where_false``."""
    cov_rows = rows.reshape(-1, *([1] * (where_true.cov.ndim - 1)))
    return Gaussian(
        np.where(rows[:, None], where_true.mean, where_false.mean),
        np.where(cov_rows, where_true.cov, where_false.cov),
    )


def mean_policy(state: AgentState) -> FloatArray:
    """The current policy without exploration ``(n_runs, n_params)``.

    The search mean in policy search and Simultaneous, the (corrected) weights in COACH; for the
    robust hybrid the mean of the stream whose latest block cost less (the taught one before P
    ran).
    """
    race = state.race
    if race is not None and state.dist is not None:
        both = np.all(race.count > 0, axis=1)  # before P's first block: T
        mean = np.nan_to_num(race.last).mean(axis=2)
        taught = ~both | (mean[:, TAUGHT] <= mean[:, PS])
        return np.where(taught[:, None], state.dist.mean, race.ps.mean)
    return state.dist.mean if state.dist is not None else state.theta
