"""Teacher policies for the simulated teacher: a pre-trained RBF policy or a task's expert.

The paper's simulated teacher was "a previously trained policy" (Sect. 4.1): for cart-pole we ship
``data/cartpole_teacher.json``, an RBF policy trained with this project's own PI^BB-CMA (the file
records how: seed, rollouts, config, resulting cost). Tasks whose module offers an analytic
``expert(obs)`` controller (pendulum swing-up, wedge, arm IK) use it instead.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from coachlab import __version__
from coachlab.learners.features import RBFGrid
from coachlab.learners.search import Gaussian, SearchConfig, ask, tell
from coachlab.sims.base import FloatArray, Task
from coachlab.sims.registry import make
from coachlab.teaching.episodes import TeacherPolicy, finish, run_batch
from coachlab.teaching.policies import ExpertTeacher, RBFTeacher

DATA_DIR = Path(__file__).parent / "data"


def teacher_file(task_name: str, seed: int | None = None) -> Path:
    """Where a task's pre-trained RBF teacher lives (``seed``: one of the spread teachers)."""
    tail = "" if seed is None else f"_seed{seed}"
    return DATA_DIR / f"{task_name}_teacher{tail}.json"


def teacher_files(task_name: str) -> list[Path]:
    """The shipped teacher and the spread teachers of a task (sorted)."""
    return sorted(DATA_DIR.glob(f"{task_name}_teacher*.json"))


def rbf_teacher(theta: FloatArray, task: Task) -> RBFTeacher:
    """A teacher that acts with fixed RBF weights ``theta`` ``(n_features, n_action)``."""
    low, high = task.spec.action_bounds
    return RBFTeacher(np.asarray(theta, dtype=np.float64), low, high)


def load_teacher(task_name: str, kind: str = "auto") -> tuple[TeacherPolicy, dict[str, Any]]:
    """The teacher policy for a task and a description of it.

    Args:
        task_name: Registered task name.
        kind: "rbf" (the shipped pre-trained file), "expert" (the task's analytic controller) or
            "auto" (rbf when a file exists, else expert).

    Raises:
        ValueError: When the requested kind is not available for the task.
    """
    task = make(task_name)
    path = teacher_file(task_name)
    if kind in ("auto", "rbf") and path.exists():
        data = json.loads(path.read_text())
        theta = np.asarray(data["theta"], dtype=np.float64)
        info = {k: v for k, v in data.items() if k != "theta"}
        info["kind"] = "rbf"
        return rbf_teacher(theta, task), info
    if kind == "rbf":
        raise ValueError(f"no pre-trained teacher file for {task_name!r} at {path}")
    module = type(task).__module__
    return ExpertTeacher(task), {"kind": "expert", "source": f"{module}.expert_rule"}


#: Random starts a teacher's own cost is averaged over (the same seeded start distribution as
#: every rollout; the evaluation generator is seeded with :data:`EVAL_SEED`).
N_EVAL_STARTS = 50
EVAL_SEED = 2019


def teacher_cost(task_name: str, kind: str = "auto") -> float:
    """Mean episode cost of the teacher acting alone from N_EVAL_STARTS random starts."""
    task = make(task_name)
    policy, _ = load_teacher(task_name, kind)
    return policy_cost(task, RBFGrid.for_task(task.spec), policy)


def policy_cost(task: Task, grid: RBFGrid, policy: TeacherPolicy) -> float:
    """Mean episode cost of ``policy`` acting alone, judged as :func:`teacher_cost` judges."""
    rng = np.random.default_rng(EVAL_SEED)
    return float(np.mean(run_policy(task, grid, policy, N_EVAL_STARTS, rng)))


def run_policy(
    task: Task, grid: RBFGrid, policy: TeacherPolicy, n_starts: int, rng: np.random.Generator
) -> FloatArray:
    """Episode costs ``(n_starts,)`` of ``policy`` acting alone from random starts.

    An RBF policy runs as a batch of rollouts with its weights (the compiled loop where numba
    is installed; the same bits as the step loop below, which any other policy runs).
    """
    return costs_from(task, grid, policy, task.reset(n_starts, rng=rng))


def costs_from(
    task: Task,
    grid: RBFGrid,
    policy: TeacherPolicy,
    starts: FloatArray,
    max_steps: int | None = None,
) -> FloatArray:
    """Episode costs ``(n_starts,)`` of ``policy`` acting alone from given start states.

    The rollouts of :func:`run_policy` from ``starts`` ``(n_starts, n_state)`` instead of drawn
    ones (e.g. the starts of a live session's episodes), over ``max_steps`` steps (None: the
    task's horizon).
    """
    n_starts = starts.shape[0]
    horizon = task.spec.max_steps if max_steps is None else max_steps
    if isinstance(policy, RBFTeacher):
        weights = np.repeat(policy.theta[None], n_starts, axis=0)
        unused = np.random.default_rng(0)  # no teacher, given starts: nothing is drawn
        return run_batch(task, grid, weights, rng=unused, starts=starts, max_steps=horizon).costs
    states = np.array(starts, dtype=np.float64)
    total = np.zeros(n_starts)
    n_steps = np.zeros(n_starts, dtype=np.int64)
    failed = np.zeros(n_starts, dtype=bool)
    active = np.ones(n_starts, dtype=bool)
    for _ in range(horizon):
        obs = task.observe(states)
        actions = policy(obs, grid(obs))
        total += np.where(active, task.step_cost(states, actions), 0.0)
        n_steps += active
        states = np.where(active[:, None], task.step(states, actions), states)
        newly = task.is_failed(states) & active
        failed |= newly
        active &= ~newly
        if not active.any():
            break
    costs = finish(task, total, states, n_steps, failed, np.zeros(n_starts, np.int64), horizon)
    return costs.costs


@dataclass(frozen=True)
class Recipe:
    """How a shipped RBF teacher is made (recorded in its file; ``coachlab teachers build``).

    ``n_candidates`` independent PI^BB-CMA runs of ``n_rollouts`` rollouts each are searched in
    lock-step from the zero policy, every rollout from the task's random start distribution. The
    teacher is picked by a criterion fixed before any learning result is seen: each candidate's
    final search mean is run alone from ``n_eval_starts`` random starts, and the candidate with
    the lowest mean cost ("best"; or the median) is kept.

    Attributes:
        task: Registered task name.
        n_rollouts: Rollouts per candidate run.
        n_candidates: Independent candidate runs.
        pick: "best" or "median" candidate by its own mean cost.
        seed: Seed of the training generator (the selection uses ``(seed, 1)``).
        n_eval_starts: Random starts each candidate is judged on.
        floor: PI^BB-CMA std floor (fraction of sigma0) of the teacher's training.
    """

    task: str = "cartpole"
    n_rollouts: int = 1500
    n_candidates: int = 10
    pick: str = "best"
    seed: int = 0
    n_eval_starts: int = 20
    floor: float = 1.0

    def __post_init__(self) -> None:
        if self.pick not in ("best", "median"):
            raise ValueError(f"pick must be 'best' or 'median', got {self.pick!r}")
        if self.n_rollouts < 10 or self.n_candidates < 1 or self.n_eval_starts < 1:
            raise ValueError("n_rollouts >= 10, n_candidates >= 1 and n_eval_starts >= 1")


def build_teacher(recipe: Recipe, *, progress: bool = True) -> dict[str, Any]:
    """Train an RBF teacher from ``recipe`` and return the teacher file's content.

    Deterministic: the same recipe gives the same bits (``theta`` written with ``repr`` floats).
    """
    task = make(recipe.task)
    grid = RBFGrid.for_task(task.spec)
    config = replace(SearchConfig.for_method("pibb-cma"), floor=recipe.floor)
    rng = np.random.default_rng(recipe.seed)
    n_features, n_action = grid.n_features, task.spec.n_action
    n_cand = recipe.n_candidates
    dist = Gaussian.isotropic(np.zeros((n_cand, n_features * n_action)), config.sigma0)
    n_updates = recipe.n_rollouts // config.n_samples
    shape = (n_cand * config.n_samples, n_features, n_action)
    for _ in tqdm(range(n_updates), desc=f"training {recipe.task} teacher", disable=not progress):
        thetas = ask(dist, config.n_samples, rng=rng)
        batch = run_batch(task, grid, thetas.reshape(shape), rng=rng)
        dist = tell(config, dist, thetas, batch.costs.reshape(n_cand, config.n_samples))
    means = dist.mean.reshape(n_cand, n_features, n_action)
    n_eval = recipe.n_eval_starts
    repeated = np.repeat(means, n_eval, axis=0)
    select_rng = np.random.default_rng((recipe.seed, 1))
    own = run_batch(task, grid, repeated, rng=select_rng).costs.reshape(n_cand, n_eval).mean(1)
    order = np.argsort(own, kind="stable")
    chosen = int(order[0] if recipe.pick == "best" else order[len(order) // 2])
    theta = means[chosen]
    cost = float(
        np.mean(
            run_policy(
                task,
                grid,
                rbf_teacher(theta, task),
                N_EVAL_STARTS,
                np.random.default_rng(EVAL_SEED),
            )
        )
    )
    return {
        "task": recipe.task,
        "made_by": "coachlab teachers build (coachlab.teaching.teachers.build_teacher: "
        f"PI^BB-CMA, {recipe.pick} of {n_cand} runs by own cost from random starts)",
        "command": f"coachlab teachers build {recipe.task}",
        "coachlab_version": __version__,
        "recipe": asdict(recipe),
        "search_config": asdict(config),
        "candidate_costs": own.tolist(),
        "chosen": chosen,
        "cost": cost,
        "cost_definition": f"mean over {N_EVAL_STARTS} random starts (seed {EVAL_SEED})",
        "theta": theta.tolist(),
    }


def recipe_of(path: Path) -> Recipe:
    """The recipe recorded in a teacher file."""
    return Recipe(**json.loads(path.read_text())["recipe"])


def same_bits(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Whether two teacher files hold bit-identical weights."""
    ta = np.asarray(a["theta"], dtype=np.float64)
    tb = np.asarray(b["theta"], dtype=np.float64)
    return ta.shape == tb.shape and ta.tobytes() == tb.tobytes()


def write_teacher(data: dict[str, Any], path: Path) -> None:
    """Write a teacher file (atomically)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=1))
    tmp.replace(path)
