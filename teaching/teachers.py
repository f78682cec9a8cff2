"""Teacher policies for the simulated teacher: a pre-trained RBF policy or a task's expert.

The paper's simulated teacher was "a previously trained policy" (Sect. 4.1): for cart-pole we ship
``data/cartpole_teacher.json``, an RBF policy trained with this project's own PI^BB-CMA (the file
records how: seed, rollouts, config, resulting cost). Tasks whose module offers an analytic
``expert(obs)`` controller (pendulum swing-up, wedge, arm IK) use it instead.
"""

from __future__ import annotations

import json
from dataclasses import asdict, replace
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


def teacher_file(task_name: str) -> Path:
    """Where a task's pre-trained RBF teacher lives."""
    return DATA_DIR / f"{task_name}_teacher.json"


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


def teacher_cost(task_name: str, kind: str = "auto") -> float:
    """Episode cost of the teacher acting alone from the task's start state."""
    task = make(task_name)
    policy, _ = load_teacher(task_name, kind)
    grid = RBFGrid.for_task(task.spec)
    return float(_run_policy(task, grid, policy)[0])


def _run_policy(task: Task, grid: RBFGrid, policy: TeacherPolicy) -> FloatArray:
    """Episode cost ``(1,)`` of ``policy`` acting alone from the task's start state."""
    spec = task.spec
    states = task.reset(1)
    total = np.zeros(1)
    n_steps = np.zeros(1, dtype=np.int64)
    failed = np.zeros(1, dtype=bool)
    for _ in range(spec.max_steps):
        obs = task.observe(states)
        actions = policy(obs, grid(obs))
        total += task.step_cost(states, actions)
        n_steps += 1
        states = task.step(states, actions)
        if task.is_failed(states)[0]:
            failed[0] = True
            break
    return finish(task, total, states, n_steps, failed, np.zeros(1, np.int64), spec.max_steps).costs


def train_rbf_teacher(
    task_name: str,
    *,
    n_rollouts: int = 1500,
    n_candidates: int = 10,
    pick: str = "best",
    start_noise: float = 0.0,
    seed: int = 0,
    progress: bool = True,
) -> dict[str, Any]:
    """Train an RBF teacher with PI^BB-CMA and return the teacher file's content.

    ``n_candidates`` independent runs of ``n_rollouts`` rollouts each are searched in lock-step;
    the teacher is the final search mean of the best run: an imperfect, PS-trained policy, like
    the paper's pre-trained teacher.
    """
    task = make(task_name)
    eval_task = task
    if start_noise > 0:
        params = getattr(task, "params", None)
        if params is None or not hasattr(params, "start_noise"):
            raise ValueError(f"task {task_name!r} has no start_noise parameter")
        task = type(task)(replace(params, start_noise=start_noise))  # type: ignore[call-arg]
    grid = RBFGrid.for_task(task.spec)
    config = SearchConfig.for_method("pibb-cma")
    rng = np.random.default_rng(seed)
    n_features, n_action = grid.n_features, task.spec.n_action
    dist = Gaussian.isotropic(np.zeros((n_candidates, n_features * n_action)), config.sigma0)
    n_updates = n_rollouts // config.n_samples
    shape = (n_candidates * config.n_samples, n_features, n_action)
    for _ in tqdm(range(n_updates), desc=f"training {task_name} teacher", disable=not progress):
        thetas = ask(dist, config.n_samples, rng=rng)
        batch = run_batch(task, grid, thetas.reshape(shape), rng=rng)
        dist = tell(config, dist, thetas, batch.costs.reshape(n_candidates, config.n_samples))
    means = dist.mean.reshape(n_candidates, n_features, n_action)
    final = run_batch(task, grid, means, rng=rng).costs
    order = np.argsort(final, kind="stable")
    chosen = int({"best": order[0], "median": order[len(order) // 2], "worst": order[-1]}[pick])
    theta = means[chosen]
    cost = float(_run_policy(eval_task, grid, rbf_teacher(theta, eval_task))[0])
    return {
        "task": task_name,
        "made_by": f"coachlab.teaching.teachers.train_rbf_teacher (PI^BB-CMA, {pick} of "
        f"{n_candidates} runs)",
        "command": f"python -m coachlab.teaching.teachers {task_name} --rollouts {n_rollouts} "
        f"--candidates {n_candidates} --pick {pick} --start-noise {start_noise} --seed {seed}",
        "coachlab_version": __version__,
        "seed": seed,
        "n_rollouts": n_updates * config.n_samples,
        "candidate_costs": final.tolist(),
        "start_noise": start_noise,
        "search_config": asdict(config),
        "cost": cost,
        "theta": theta.tolist(),
    }


def main() -> None:
    """Re-make the shipped cart-pole teacher: ``python -m coachlab.teaching.teachers``."""
    import argparse

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("task", nargs="?", default="cartpole")
    parser.add_argument("--rollouts", type=int, default=1500)
    parser.add_argument("--candidates", type=int, default=10)
    parser.add_argument("--pick", choices=("best", "median", "worst"), default="best")
    parser.add_argument("--start-noise", type=float, default=0.0)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    data = train_rbf_teacher(
        args.task,
        n_rollouts=args.rollouts,
        n_candidates=args.candidates,
        pick=args.pick,
        start_noise=args.start_noise,
        seed=args.seed,
    )
    DATA_DIR.mkdir(exist_ok=True)
    teacher_file(args.task).write_text(json.dumps(data, indent=1))
    print(f"{args.task} teacher: cost {data['cost']:.1f} -> {teacher_file(args.task)}")


if __name__ == "__main__":
    main()
