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
from numpy.typing import ArrayLike, NDArray

from coachlab.learners.robust import BoolArray, RobustConfig, displacement, trusts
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
        robust: The robust hybrid's trial (:mod:`coachlab.learners.robust`).
    """

    agent: str
    search: SearchConfig
    n_coach: int = 0
    robust: RobustConfig = RobustConfig()

    def __post_init__(self) -> None:
        if self.agent not in AGENTS:
            raise ValueError(f"unknown agent {self.agent!r}; known agents: {', '.join(AGENTS)}")
        if self.n_coach < 0:
            raise ValueError(f"n_coach must be >= 0, got {self.n_coach}")
        if self.agent == "robust" and self.robust.n_trial > self.search.n_samples:
            raise ValueError(
                f"the robust trial ({self.robust.n_trial} rollouts) must fit in one iteration "
                f"(M = {self.search.n_samples})"
            )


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
        trusted: Robust hybrid after its trial: ``(n_runs,)`` whether each run trusts its
            teacher (runs Alg. 4) or not (runs pure PS); None during the trial and elsewhere.
        evidence: Robust hybrid: ``(n_runs, 2)`` the trial's summed displacement [full-size
            corrections] and corrections so far, else None.
    """

    phase: Phase
    theta: FloatArray
    dist: Gaussian | None
    samples: FloatArray | None
    done: FloatArray
    costs: FloatArray
    n_rollouts: int = 0
    n_updates: int = 0
    trusted: BoolArray | None = None
    evidence: FloatArray | None = None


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
        search = plan.search
        dist = Gaussian.isotropic(theta0, search.sigma0, full=search.full_covariance)
        evidence = np.zeros((theta0.shape[0], 2))
        return AgentState("robust", theta0.copy(), dist, None, done, costs, evidence=evidence)
    return _search_from(plan, theta0, rng)


def is_taught(state: AgentState) -> bool:
    """Whether the next rollouts take corrections (COACH runs inside them)."""
    return state.phase != "ps"


def advised(state: AgentState) -> BoolArray:
    """Which runs take corrections in the next rollouts ``(n_runs,)``.

    All runs while :func:`is_taught`, except the robust hybrid's runs that did not trust their
    teacher after the trial (they run pure policy search).
    """
    n_runs = state.theta.shape[0]
    if state.trusted is not None:
        return state.trusted.copy()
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
    n_feedback: ArrayLike | None = None,
) -> AgentState:
    """The state after rollouts ran (the first k of :func:`next_thetas`).

    Args:
        plan: The agent.
        state: The state the rollouts started from.
        theta_start: ``(n_runs, k, n_params)`` weights they started with.
        theta_end: ``(n_runs, k, n_params)`` weights they ended with (COACH's theta').
        costs: ``(n_runs, k)`` their episode costs.
        rng: Source of new policy-search samples.
        n_feedback: ``(n_runs, k)`` corrections (steps with advice) in each rollout; the robust
            hybrid's trial needs them, the other agents ignore them.

    Raises:
        ValueError: The robust hybrid's trial without ``n_feedback``.
    """
    if state.phase == "robust":
        if state.trusted is None and n_feedback is None:
            raise ValueError("the robust hybrid's trial needs n_feedback (corrections per rollout)")
        return _after_robust(plan, state, theta_start, theta_end, costs, n_feedback, rng=rng)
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


def _after_robust(
    plan: Plan,
    state: AgentState,
    theta_start: FloatArray,
    theta_end: FloatArray,
    costs: FloatArray,
    n_feedback: ArrayLike | None,
    *,
    rng: np.random.Generator,
) -> AgentState:
    """The robust hybrid's step (learners/robust.py): Alg. 4 per trusted run, PS per other run.

    During the trial every run follows Alg. 4. When it ends, the runs that do not trust their
    teacher sample the rest of the first iteration from its distribution, still
    N(theta_0, sigma0^2 I) (the trial fits in one iteration, and Alg. 4 changes the distribution
    only in the update). Their trial rollouts never enter an update (the first one is on the
    iteration's other M - n_trial samples), and from then on they hand nothing on: every rollout
    is a fresh sample of the iteration's distribution and the update uses the sampled weights -
    pure policy search, on PS's own schedule of updates. Random numbers are drawn as Alg. 4
    draws them (a fresh sample per rollout, none after an update) unless a run needs a sample
    there, so with every run trusted the hybrid is Simultaneous bit for bit.
    """
    assert state.dist is not None and state.evidence is not None
    search = plan.search
    n_runs = costs.shape[0]
    n_rollouts = state.n_rollouts + costs.shape[1]
    trusted, evidence, dist = state.trusted, state.evidence, state.dist
    # A run that does not trust its teacher keeps the weights it sampled, never a theta'.
    ps_rows = np.zeros(n_runs, bool) if trusted is None else ~trusted
    kept_end = np.where(ps_rows[:, None, None], theta_start, theta_end)
    done = np.concatenate([state.done, kept_end], axis=1)
    all_costs = np.concatenate([state.costs, costs], axis=1)
    n_skip = np.zeros(n_runs, int)  # entries of this iteration a run's update leaves out
    if trusted is None:
        assert n_feedback is not None
        moved = displacement(theta_start, theta_end, plan.robust.error)
        n_corrections = np.sum(np.asarray(n_feedback, dtype=np.float64), axis=1)
        evidence = evidence + np.stack([moved, n_corrections], axis=1)
        if n_rollouts >= plan.robust.n_trial:
            trusted = trusts(plan.robust, evidence[:, 0], evidence[:, 1])
            ps_rows = ~trusted
    if trusted is not None and state.n_updates == 0:
        n_skip = np.where(~trusted, plan.robust.n_trial, 0)
    if all_costs.shape[1] == search.n_samples:
        dist = _robust_update(search, dist, done, all_costs, n_skip)
        empty_done, empty_costs = _empty(*dist.mean.shape)
        theta = dist.mean.copy()
        if np.any(ps_rows):
            theta = np.where(ps_rows[:, None], ask(dist, 1, rng=rng)[:, 0, :], theta)
        return AgentState(
            "robust",
            theta,
            dist,
            None,
            empty_done,
            empty_costs,
            n_rollouts,
            state.n_updates + 1,
            trusted=trusted,
            evidence=evidence,
        )
    # Alg. 4 lines 6 and 8 for a trusted run (or one on trial); a fresh sample for a PS run.
    end = theta_end[:, -1, :]
    handed_on = np.any(end != theta_start[:, -1, :], axis=1) & ~ps_rows
    fresh = ask(dist, 1, rng=rng)[:, 0, :]
    theta = np.where(handed_on[:, None], end, fresh)
    return replace(
        state,
        theta=theta,
        dist=dist,
        done=done,
        costs=all_costs,
        n_rollouts=n_rollouts,
        trusted=trusted,
        evidence=evidence,
    )


def _robust_update(
    search: SearchConfig,
    dist: Gaussian,
    done: FloatArray,
    costs: FloatArray,
    n_skip: NDArray[np.int_],
) -> Gaussian:
    """PS update per run on the iteration's entries from ``n_skip`` on (all of them: tell).

    A run whose entries were all skipped keeps its distribution (a trial as long as M).
    """
    new = tell(search, dist, done, costs)
    mean, cov = new.mean.copy(), new.cov.copy()
    for skip in np.unique(n_skip[n_skip > 0]):
        rows = n_skip == skip
        if skip >= costs.shape[1]:
            mean[rows], cov[rows] = dist.mean[rows], dist.cov[rows]
            continue
        sub = Gaussian(dist.mean[rows], dist.cov[rows])
        part = tell(search, sub, done[rows, skip:], costs[rows, skip:])
        mean[rows], cov[rows] = part.mean, part.cov
    return Gaussian(mean, cov)


def mean_policy(state: AgentState) -> FloatArray:
    """The current policy without exploration ``(n_runs, n_params)``.

    The search mean in policy search and Simultaneous, the (corrected) weights in COACH.
    """
    return state.dist.mean if state.dist is not None else state.theta
