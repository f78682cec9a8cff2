"""An experiment's units of work: blocks of seeded runs of one agent at one eta.

An experiment is split into blocks (one agent, one eta, up to ``block_runs`` runs), each with its
own random stream derived from ``(seed, agent, eta, first run)``. So the results do not depend on
where, in what order or in how many processes the blocks run, and an interrupted experiment
resumes from its finished blocks.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from coachlab.sims.registry import make
from coachlab.teaching.agents import PS_AGENTS, Curves, run_agent
from coachlab.teaching.episodes import TeacherPolicy
from coachlab.teaching.experiments.spec import ExperimentSpec
from coachlab.teaching.teachers import load_teacher


@dataclass(frozen=True)
class Block:
    """One unit of work: runs ``first_run .. first_run + n_runs - 1`` of an agent at one eta."""

    agent: str
    eta: float
    first_run: int
    n_runs: int

    @property
    def name(self) -> str:
        """File-safe identity."""
        return (
            f"{self.agent}_eta{self.eta:g}_runs{self.first_run}-{self.first_run + self.n_runs - 1}"
        )

    def seed(self, master: int) -> np.random.SeedSequence:
        """The block's own seed, independent of scheduling."""
        agent_id = zlib.crc32(self.agent.encode())
        return np.random.SeedSequence(
            [master, agent_id, int(round(self.eta * 1e6)), self.first_run]
        )

    def n_rollouts(self, spec: ExperimentSpec) -> int:
        """Rollouts of the block (runs x rollouts): what its progress reports add up to."""
        return self.n_runs * spec.rollouts


def blocks(spec: ExperimentSpec) -> list[Block]:
    """All blocks of an experiment (PS agents only at the first eta: they ignore eta)."""
    out = []
    for agent in spec.learning_agents:
        etas = spec.eta[:1] if agent in PS_AGENTS else spec.eta
        for eta in etas:
            for first in range(0, spec.runs, spec.block_runs):
                out.append(Block(agent, eta, first, min(spec.block_runs, spec.runs - first)))
    return out


def total_rollouts(spec: ExperimentSpec) -> int:
    """Rollouts of a whole experiment (the budget a server caps).

    Every (agent, eta) pair of :func:`blocks` runs ``runs`` x ``rollouts``; counted without
    listing the blocks, so it is cheap for any input.
    """
    pairs = sum(1 if agent in PS_AGENTS else len(spec.eta) for agent in spec.learning_agents)
    return pairs * spec.runs * spec.rollouts


def run_block(
    spec: ExperimentSpec,
    block: Block,
    progress: Callable[[int], None] | None = None,
    teacher: TeacherPolicy | None = None,
) -> Curves:
    """Run one block in this process.

    Args:
        spec: The experiment.
        block: Which runs.
        progress: Called with the number of rollouts done since the last call (they add up to
            :meth:`Block.n_rollouts`); it may raise to stop the block.
        teacher: A teacher policy instead of the one ``spec.teacher`` names (the spread over
            teachers runs the same blocks under each shipped teacher).

    Returns:
        The block's curves ``(block.n_runs, spec.rollouts)``.
    """
    task = make(spec.task)
    if teacher is None:
        teacher, _ = load_teacher(spec.task, spec.teacher)
    rng = np.random.default_rng(block.seed(spec.seed))
    return run_agent(
        task,
        block.agent,
        block.eta,
        block.n_runs,
        spec.rollouts,
        config=spec.agent_config(),
        teacher=teacher,
        rng=rng,
        progress=progress or (lambda n: None),
    )
