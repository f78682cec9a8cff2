"""Headless and live-tick speed, as ratios measured in one run.

- Cart-pole steps/s of the batched kernel (numpy reference and compiled, single-threaded: the
  compiled row loop runs on one core) vs. Gymnasium CartPole-v1 stepped one env at a time; ours
  include the 256 RBF features and the policy, Gymnasium steps the physics alone.
- Every task's compiled and numpy steps/s (the compiled path covers all four tasks).
- A live cart-pole ``TeachingSession`` tick (``handle(Tick())``: one kernel step, the frame and
  the publish effect) in microseconds of session work, with numpy and with compiled steps.

Absolute times on a shared 2-core box are noisy; each figure is the best of a few repeats.
``python -m coachlab.bench.headless``.
"""

from __future__ import annotations

import json
import time

import numpy as np

from coachlab.learners.features import RBFGrid
from coachlab.sims.registry import make, task_names
from coachlab.teaching.episodes import run_batch
from coachlab.teaching.teachers import teacher_file


def _balancing_theta(n_runs: int) -> np.ndarray:
    """The shipped teacher's weights: every row balances for the whole 5000 steps."""
    theta = np.asarray(json.loads(teacher_file("cartpole").read_text())["theta"])
    return np.repeat(theta[None], n_runs, axis=0)


def batched_steps_per_second(backend: str, n_runs: int = 50, repeats: int = 3) -> float:
    """Simulated steps/s of ``run_batch`` for ``n_runs`` full-length (5000-step) rollouts."""
    task = make("cartpole")
    grid = RBFGrid.for_task(task.spec)
    theta = _balancing_theta(n_runs)
    run_batch(task, grid, theta[:2], rng=np.random.default_rng(0), max_steps=5, backend=backend)
    best = 0.0
    for _ in range(repeats):
        start = time.perf_counter()
        batch = run_batch(task, grid, theta, rng=np.random.default_rng(0), backend=backend)
        best = max(best, float(batch.n_steps.sum()) / (time.perf_counter() - start))
    return best


def task_steps_per_second(name: str, backend: str, n_runs: int = 20) -> float:
    """Steps/s of full-length rollouts of any task (small random weights; failures end early)."""
    task = make(name)
    grid = RBFGrid.for_task(task.spec)
    theta = np.random.default_rng(0).normal(0, 0.01, (n_runs, grid.n_features, task.spec.n_action))
    run_batch(task, grid, theta[:1], rng=np.random.default_rng(0), max_steps=2, backend=backend)
    start = time.perf_counter()
    batch = run_batch(task, grid, theta, rng=np.random.default_rng(0), backend=backend)
    return float(batch.n_steps.sum()) / (time.perf_counter() - start)


def live_tick_microseconds(backend: str, n_ticks: int = 3000, repeats: int = 3) -> float:
    """Session work of one cart-pole ``TeachingSession`` tick [us] (best of ``repeats``)."""
    from coachlab.teaching.episodes import warm_kernel
    from coachlab.teaching.events import Tick
    from coachlab.teaching.session import SessionConfig, TeachingSession

    session = TeachingSession(SessionConfig(seed=0), backend=backend)
    if backend == "numba":
        warm_kernel(session.task)
    tick = Tick()
    for _ in range(100):
        session.handle(tick)
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(n_ticks):
            session.handle(tick)
        best = min(best, (time.perf_counter() - start) / n_ticks * 1e6)
    return float(best)


def gymnasium_steps_per_second(n_envs: int = 50, n_steps: int = 400, repeats: int = 3) -> float:
    """Simulated steps/s of Gymnasium CartPole-v1 stepped env by env (no policy cost at all)."""
    import gymnasium as gym

    envs = [gym.make("CartPole-v1") for _ in range(n_envs)]
    for i, env in enumerate(envs):
        env.reset(seed=i)
    best = 0.0
    for _ in range(repeats):
        start = time.perf_counter()
        for t in range(n_steps):
            for env in envs:
                _, _, terminated, truncated, _ = env.step(t % 2)
                if terminated or truncated:
                    env.reset()
        best = max(best, n_envs * n_steps / (time.perf_counter() - start))
    return best


def pibb_cma_run_seconds(n_rollouts: int = 1000) -> tuple[float, float]:
    """Seconds for one PI^BB-CMA cart-pole run of ``n_rollouts`` and its final mean-policy cost."""
    from coachlab.teaching.agents import AgentConfig, run_agent
    from coachlab.teaching.teachers import load_teacher

    task = make("cartpole")
    teacher, _ = load_teacher("cartpole")
    start = time.perf_counter()
    curves = run_agent(task, "pibb-cma", 0.0, 1, n_rollouts, config=AgentConfig(),
                       teacher=teacher, rng=np.random.default_rng(0))  # fmt: skip
    elapsed = time.perf_counter() - start
    final = curves.policy_cost[0][~np.isnan(curves.policy_cost[0])][-1]
    return elapsed, float(final)


def main() -> None:
    """Print the headless benchmark."""
    ref = gymnasium_steps_per_second()
    numpy_rate = batched_steps_per_second("numpy")
    print("headless cart-pole, 50 runs x 5000 steps, RBF(256) features + policy + dynamics")
    print(f"  gymnasium loop     : {ref:12,.0f} steps/s (CartPole-v1, env by env, physics only)")
    print(f"  coachlab numpy     : {numpy_rate:12,.0f} steps/s   ratio {numpy_rate / ref:5.1f}x")
    try:
        fast = batched_steps_per_second("numba")
    except ValueError as exc:
        print(f"  coachlab compiled  : unavailable ({exc})")
        return
    ratio = fast / ref
    print(
        f"  coachlab compiled  : {fast:12,.0f} steps/s   ratio {ratio:5.1f}x per core (target 40x)"
    )
    print("every task, 20 runs, full-length rollouts (steps/s):")
    for name in task_names():
        compiled, numpy_ = (task_steps_per_second(name, b) for b in ("numba", "numpy"))
        print(f"  {name:9s} compiled {compiled:12,.0f}   numpy {numpy_:10,.0f}")
    print("live cart-pole TeachingSession tick (session work per tick):")
    for backend in ("numpy", "numba"):
        print(
            f"  {backend:6s} steps   : {live_tick_microseconds(backend):7.1f} us (target <= 20 us)"
        )
    seconds, final = pibb_cma_run_seconds()
    print(f"PI^BB-CMA, 1 run x 1000 rollouts: {seconds:.1f} s, final mean-policy cost {final:.0f}")


if __name__ == "__main__":
    main()
