"""The robust hybrid: a taught stream and a pure policy-search stream race on one rollout budget.

Beyond the paper. Why wrong advice hurts Simultaneous COACH+PS (paper Alg. 4; measured on
cart-pole, eta = 0.4, epsilon x 0.95): every corrected theta' is handed on to the next rollout and
the PS update averages those theta', so the search mean *is* COACH's random walk under 40 % flipped
advice (E[h] = 0.2 sign), and the covariance, adapted (eq. 6) to the spread of the chained theta',
is tiny - the samples that would let policy search recover are never drawn. A rule that reads
the teacher's reliability from his corrections (the previous ``robust``: a coherence threshold)
needs a threshold, and one fitted to one teacher did not carry over to the rebuilt ones.

So each run keeps two learners and lets the cost decide, the signal policy search measures
anyway:

- the *taught* stream T is Simultaneous COACH+PS (Alg. 4: its distribution, its chained theta');
- the *PS* stream P is pure PI^BB-CMA from the start weights (the same search config, sigma0
  exploration), which no teacher ever touches.

The rollouts come in blocks of one search iteration (M rollouts): each block of a run belongs to
one stream, which runs its M rollouts and makes its update; the other stream waits, unchanged.
Every rollout of either stream counts in the one budget, and the executed cost of a rollout is
what its stream paid. Two blocks are compared by the difference of their mean costs against
``z`` standard errors (Welch: sqrt(s_a^2/M + s_b^2/M), s the blocks' sample standard
deviations). :func:`schedule` decides every run's next block after every block:

1. The first ``n_sure`` blocks are taught (the paper's epsilon is highest then, and a taught
   stream needs a few iterations to show anything), and up to ``n_first`` while the taught
   stream's costs point down at all (least-squares slope below 0, as in 3 without a margin).
   So a teacher whose pupil is flat hands over after ``n_sure`` blocks in about half the runs
   (a flat slope is negative by chance in the other half), and a good teacher's slow starter
   gets one more block if its costs have begun to fall.
2. Where one stream's latest block is ahead of the other's beyond the margin by d, the laggard
   waits ``ceil(d / s_lag)`` blocks of the leader between two of its own, s_lag the spread of
   the laggard's latest block: the iterations it would need to close the gap if one moved its
   mean by one spread of its own costs. A laggard close behind gets its chances back soon, one
   far behind (the pendulum's policy search behind a good teacher's pupil) practically never.
   With ``chance_until`` set, after that many blocks the taught stream's chance as the
   laggard needs the trend test of 3 too.
3. Otherwise - the race level, or policy search less than one of its spreads behind, or not
   run yet - the teacher has to *earn* the block: T runs while it is improving, the
   least-squares slope of its executed costs on its rollout index, over all of its rollouts so
   far, below zero beyond ``z`` of its standard errors; else P runs (an open race goes to
   policy search, which needs no teacher). The trend test uses every rollout of T, not only the
   latest and the first block's means (a Welch test of those two found fewer improving runs).

The decision is re-taken after every block, from the costs alone: nothing is fitted to a teacher
or a task (``z`` is a significance level, the patience is in the laggard's own cost unit). A
stream that does not run does not change, so its latest block stays a fair sample of what it
would give now. A teacher who is wrong (eta = 0.4: the taught stream stalls near its start) or
consistently wrong (eta = 1: it gets worse) stops earning blocks after ``n_sure`` or
``n_first``, and the run
goes on as PI^BB-CMA delayed by those blocks, its exploration intact (P's covariance never saw
a corrected theta'); a good teacher keeps T improving or far ahead, and P rarely runs. Not
caught in time: a teacher whose pupil does better than policy search's first iterations without
improving (a consistently wrong teacher whose policy fails late), who keeps rollouts until
policy search's probes overtake it. The rule lives in :func:`coachlab.learners.agent.after`,
which the headless runner and every rollout backend (numpy or compiled) share.

What limits it: at eta = 0.4 the PS stream starts 2 or 3 blocks late, where PI^BB-CMA takes
off, and no test on the costs can shorten that much: at eta = 0 many of a good teacher's runs
have not improved beyond the margin after 2 blocks, so they look like eta = 0.4 runs, and with
only 2 taught blocks `robust` fell behind Simultaneous at eta = 0 (``n_sure``). And the
hand-over is not the whole delay: the wrong teacher wins blocks back later, as the laggard's
chance (step 2), while his flat pupil is ahead of policy search's exploring samples (step 2),
and from the trend test's false positives (step 3), so policy search runs fewer of the
rollouts and fewer of its runs balance by the end than PI^BB-CMA's; at eta = 0 the same
patience keeps a good teacher's slow starters. How many blocks each reason gives whom, per
master seed, rule and eta, is the generated block table of docs/reproduction.md ("Beyond the
paper"; bench/robust_blocks.py replays every stored run's decisions through :func:`decide`
and :func:`record`, the functions the agent runs). Tried and dropped (measured once, not
stored): letting P's update reuse T's executed rollouts (its mean over both blocks, its
covariance over its own samples only): early on T's pupil costs less than P's wide samples,
so T's theta' took the weight and pulled P back to the start (behind PI^BB-CMA at more
rollouts at eta = 0.4); and refusing T the blocks it wins by being far ahead of P's first
iterations unless it also improves (no fewer rollouts behind: the runs that went back to T
were not what made the gap).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from coachlab.learners.search import Gaussian
from coachlab.sims.base import FloatArray

BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int_]

#: Index of the taught stream (Alg. 4) and of the pure policy-search stream in per-stream arrays.
TAUGHT, PS = 0, 1


@dataclass(frozen=True)
class RobustConfig:
    """Robust-hybrid parameters: how the race between the two streams is decided."""

    z: float = 1.5
    """Significance margin in standard errors of a difference of two blocks' mean costs (Welch),
    one-sided 93 %. Measured on cart-pole (50 runs, the shipped teacher, before the far-ahead
    step of :func:`schedule`): z = 2 left `robust` beyond the bands behind Simultaneous at 8
    rollouts at eta = 0, z = 1.5 at 2; behind PI^BB-CMA at eta = 0.4 both at 5."""
    n_first: int = 3
    """Taught blocks at most before the PS stream's first: the teacher gets the rollouts where
    the paper's epsilon (0.6 x 0.95 per rollout) is highest (0.13 after 3 blocks of M = 10)."""
    n_sure: int = 2
    """Of the ``n_first`` blocks, the ones every run starts with; each further one only while
    the taught stream's costs point down at all (least-squares slope < 0, no margin). Chosen
    over master seeds 0-9 (docs/reproduction.md, the per-seed table; ``coachlab experiment
    --robust-sure``) by, in turn: the seeds on which both targets hold under the family-wise
    band (the target is one statement per experiment), those on which they hold per rollout,
    the total counts behind, and the mean gap to PI^BB-CMA over rollouts 21-150 at eta = 0.4.
    2 meets both targets on more seeds than 3 (all sure; 2 with no third block fell behind
    Simultaneous at eta = 0 on master seed 0, measured once, not stored); the gaps are the
    same within the seeds' spread, and one seed at a time the per-rollout counts move with the
    seed as much as with the rule. 3 gives the rule with three sure blocks."""
    chance_until: int | None = None
    """Blocks (of both streams) after which the taught stream, behind beyond the margin, gets
    the laggard's chance of :func:`schedule`'s step 2 only while its trend test (step 3) says
    it is improving; None: always (the rule as measured above). A stream that does not run
    does not change, so a flat pupil refused his chance stays refused and the run goes on as
    policy search; a good teacher's pupil that fell behind a lucky PS block keeps it while its
    costs fall. ``coachlab experiment --robust-chance-until``. With ``n_sure`` >= 2 every value
    up to 3 is the same rule (the taught stream can first be behind after 3 blocks). Over
    master seeds 0-9 (docs/reproduction.md, the per-seed table, criterion fixed before the
    runs) 3 ranks first and 10 below unset: 3 takes the laggard's chance away at eta = 0.4
    (the block table) and lowers the mean gap to PI^BB-CMA on every seed, and meets both
    targets family-wise on one seed more, but puts more rollouts behind in total, and its
    lead is that one seed. It is not the default yet: a default that changes what `robust`
    computes needs stored live sessions and stored experiment specs to keep the rule they ran
    (a session option as ``normalised_model``, a legacy value in ``spec_from_dict``, a way to
    ask the CLI for the old rule), and the headless entries of docs/reproduction.md re-run."""

    def __post_init__(self) -> None:
        if self.chance_until is not None and self.chance_until < 0:
            raise ValueError(f"chance_until must be >= 0 or None, got {self.chance_until}")
        if self.z < 0:
            raise ValueError(f"z must be >= 0, got {self.z}")
        if self.n_first < 1:
            raise ValueError(f"n_first must be >= 1, got {self.n_first}")
        if self.n_sure < 1:
            raise ValueError(f"n_sure must be >= 1, got {self.n_sure}")


@dataclass(frozen=True)
class Race:
    """Where each run's race stands (immutable; arrays over the leading run axis).

    Attributes:
        taught: ``(n_runs,)`` whether the current block is the taught stream's.
        ps: The PS stream's search distribution.
        ps_samples: ``(n_runs, M, n_params)`` the PS stream's samples for the current block (used
            by the runs whose block is P's).
        last: ``(n_runs, 2, M)`` each stream's latest block of executed costs (:data:`TAUGHT`,
            :data:`PS`); NaN before the stream's first block.
        idle: ``(n_runs, 2)`` blocks since each stream last ran.
        count: ``(n_runs, 2)`` blocks each stream has run.
        trend: ``(n_runs, 6)`` the taught stream's trend sums over its rollouts so far
            (:func:`with_block`).
    """

    taught: BoolArray
    ps: Gaussian
    ps_samples: FloatArray
    last: FloatArray
    idle: IntArray
    count: IntArray
    trend: FloatArray


def patience(config: RobustConfig, last: FloatArray) -> tuple[IntArray, IntArray]:
    """The leader of each run and how many leader blocks the laggard waits between its own.

    Args:
        config: The significance margin.
        last: ``(n_runs, 2, M)`` each stream's latest block of costs (lower is better), both
            streams with data.

    Returns:
        ``leader`` ``(n_runs,)``: :data:`TAUGHT` or :data:`PS` where that stream's mean cost is
        lower beyond the margin, -1 where the race is open; and ``wait`` ``(n_runs,)`` >= 1 (1
        where open): ``ceil(d / s_lag)``, the gap in the laggard's own sample spreads.
    """
    last = np.asarray(last, dtype=np.float64)
    m = last.shape[2]
    mean = last.mean(axis=2)
    std = last.std(axis=2, ddof=1)
    taught_lower = mean[:, TAUGHT] < mean[:, PS]
    gap = np.abs(mean[:, TAUGHT] - mean[:, PS])
    se = np.sqrt((std[:, TAUGHT] ** 2 + std[:, PS] ** 2) / m)
    is_open = gap <= config.z * se
    leader = np.where(is_open, -1, np.where(taught_lower, TAUGHT, PS))
    lag_std = np.where(taught_lower, std[:, PS], std[:, TAUGHT])
    # A laggard whose costs did not vary at all can never be expected to close the gap.
    with np.errstate(divide="ignore", invalid="ignore"):
        blocks = np.where(lag_std > 0, np.ceil(gap / lag_std), np.inf)
    wait = np.where(is_open, 1.0, np.clip(blocks, 1.0, np.iinfo(np.int32).max))
    return leader.astype(np.int_), wait.astype(np.int_)


def with_block(sums: FloatArray, costs: FloatArray) -> FloatArray:
    """A stream's trend sums ``(n_runs, 6)`` after its next block of costs ``(n_runs, M)``.

    The sums over the stream's rollouts so far, x its rollout index (0, 1, ...) and y the
    executed cost: (n, sum x, sum x^2, sum y, sum x y, sum y^2), all a least-squares line needs.
    """
    x = sums[:, :1] + np.arange(costs.shape[1])[None, :]
    add = np.stack(
        [
            np.full(costs.shape[0], float(costs.shape[1])),
            x.sum(axis=1),
            (x * x).sum(axis=1),
            costs.sum(axis=1),
            (x * costs).sum(axis=1),
            (costs * costs).sum(axis=1),
        ],
        axis=1,
    )
    out: FloatArray = sums + add
    return out


def improving(config: RobustConfig, sums: FloatArray, *, z: float | None = None) -> BoolArray:
    """Whether a stream's costs fall beyond the margin ``(n_runs,)``, from its trend sums.

    Ordinary least squares of cost on rollout index over the stream's rollouts so far: slope
    b = Cxy / Cxx (C the centred sums), standard error sqrt(s^2 / Cxx) with the residual
    variance s^2 = (Cyy - b Cxy) / (n - 2); improving where -b > z se (``z``: the config's
    unless given). Fewer than 3 rollouts, or costs that never varied: not improving.
    """
    margin = config.z if z is None else z
    n, sx, sxx, sy, sxy, syy = (sums[:, i] for i in range(6))
    with np.errstate(divide="ignore", invalid="ignore"):
        cxx = sxx - sx * sx / n
        cxy = sxy - sx * sy / n
        slope = cxy / cxx
        resid = np.maximum(syy - sy * sy / n - slope * cxy, 0.0) / (n - 2)
        se = np.sqrt(resid / cxx)
        out: BoolArray = (n >= 3) & (-slope > margin * se)
    return out


#: Why :func:`decide` gives a run's next block to its stream, one code per branch of
#: :func:`schedule`: the taught stream's (first) ``SURE``: one of the ``n_sure`` blocks every
#: run starts with; ``TRIAL``: a further one of the first ``n_first`` while its costs fall;
#: ``CHANCE``: behind, the laggard's chance after waiting (step 2); ``AHEAD``: far ahead, the
#: policy-search stream still waiting (step 2); ``TREND``: the trend test says improving
#: (step 3). The policy-search stream's: ``HAND_OVER``: its first block (the race open, the
#: teacher not improving); ``LEAD``: ahead, the taught stream waiting (step 2); ``PS_CHANCE``:
#: behind, the laggard's chance (step 2); ``OPEN``: the race level and the teacher not
#: improving (step 3).
SURE, TRIAL, CHANCE, AHEAD, TREND, HAND_OVER, LEAD, PS_CHANCE, OPEN = range(9)
#: The codes of :func:`decide` that give the block to the taught stream.
TAUGHT_REASONS = (SURE, TRIAL, CHANCE, AHEAD, TREND)
#: Names of the codes, indexed by code.
REASONS = ("sure", "trial", "chance", "ahead", "trend", "hand_over", "lead", "ps_chance", "open")


def decide(
    config: RobustConfig, last: FloatArray, idle: IntArray, count: IntArray, trend: FloatArray
) -> IntArray:
    """Each run's next block and why ``(n_runs,)``: one of the codes of :data:`REASONS`.

    Args:
        config: The race's parameters.
        last: ``(n_runs, 2, M)`` each stream's latest block of costs (NaN before its first).
        idle: ``(n_runs, 2)`` blocks since each stream last ran.
        count: ``(n_runs, 2)`` blocks each stream has run.
        trend: ``(n_runs, 6)`` the taught stream's trend sums (:func:`with_block`).
    """
    no_ps = count[:, PS] == 0
    sure = count[:, TAUGHT] < min(config.n_sure, config.n_first)
    trial = no_ps & (count[:, TAUGHT] < config.n_first) & improving(config, trend, z=0.0)
    early = sure | trial
    leader, wait = patience(config, np.where((early | no_ps)[:, None, None], 0.0, last))
    rising = improving(config, trend)
    behind = ~no_ps & (leader == PS)
    far_ahead = ~no_ps & (leader == TAUGHT) & (wait >= 2)
    chance = idle[:, TAUGHT] >= wait
    if config.chance_until is not None:
        chance &= (count.sum(axis=1) < config.chance_until) | rising
    level = np.where(rising, TREND, np.where(no_ps, HAND_OVER, OPEN))
    out: IntArray = np.select(
        [sure, trial, behind & chance, behind, far_ahead & (idle[:, PS] < wait), far_ahead],
        [SURE, TRIAL, CHANCE, LEAD, AHEAD, PS_CHANCE],
        level,
    )
    return out


def schedule(
    config: RobustConfig, last: FloatArray, idle: IntArray, count: IntArray, trend: FloatArray
) -> BoolArray:
    """Whether each run's next block is the taught stream's ``(n_runs,)`` (module docstring).

    The arguments are :func:`decide`'s; this is whether its code is one of
    :data:`TAUGHT_REASONS`.
    """
    out: BoolArray = np.isin(decide(config, last, idle, count, trend), TAUGHT_REASONS)
    return out


def fresh(n_runs: int, n_samples: int) -> tuple[FloatArray, IntArray, IntArray, FloatArray]:
    """The race's bookkeeping before the first block, shaped as in :func:`decide`.

    Returns:
        ``last`` (all NaN), ``idle``, ``count`` and ``trend`` (zeros).
    """
    last = np.full((n_runs, 2, n_samples), np.nan)
    idle, count = np.zeros((n_runs, 2), np.int_), np.zeros((n_runs, 2), np.int_)
    return last, idle, count, np.zeros((n_runs, 6))


def record(
    last: FloatArray,
    idle: IntArray,
    count: IntArray,
    trend: FloatArray,
    taught: BoolArray,
    costs: FloatArray,
) -> tuple[FloatArray, IntArray, IntArray, FloatArray]:
    """The bookkeeping of :func:`decide` after a block (new arrays; the inputs are unchanged).

    Args:
        last: ``(n_runs, 2, M)`` each stream's latest block of costs, before the block.
        idle: ``(n_runs, 2)`` blocks since each stream last ran, before the block.
        count: ``(n_runs, 2)`` blocks each stream has run, before the block.
        trend: ``(n_runs, 6)`` the taught stream's trend sums, before the block.
        taught: ``(n_runs,)`` whether the block was the taught stream's.
        costs: ``(n_runs, M)`` the block's executed costs.
    """
    last = last.copy()
    last[taught, TAUGHT] = costs[taught]
    last[~taught, PS] = costs[~taught]
    ran = np.stack([taught, ~taught], axis=1)
    idle = np.where(ran, 0, idle + 1)
    count = count + ran
    trend = np.where(taught[:, None], with_block(trend, costs), trend)
    return last, idle, count, trend
