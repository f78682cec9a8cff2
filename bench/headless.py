"""Headless speed: batched cart-pole + RBF policy vs. Gymnasium CartPole-v1 stepped one at a time.

Both are measured in this run on this machine; the ratio is what to read (absolute times on a
shared 2-core box are noisy).
"""

from __future__ import annotations

import time

import numpy as np

from coachlab.learners.features import RBFGrid
from coachlab.learners.policy import act
from coachlab.sims.registry import make


def batched_steps_per_second(n_runs: int = 50, n_steps: int = 5000) -> float:
    """Simulated steps/s of ours: features + policy + dynamics for ``n_runs`` rows per call."""
    task = make("cartpole")
    grid = RBFGrid.for_task(task.spec)
    rng = np.random.default_rng(0)
    theta = rng.normal(0.0, 1.0, (n_runs, grid.n_features, 1))
    low, high = task.spec.action_bounds
    states = task.reset(n_runs)
    start = time.perf_counter()
    for _ in range(n_steps):
        actions = act(grid(task.observe(states)), theta, low, high)
        states = task.step(states, actions)
        states[task.is_failed(states)] = 0.0  # keep every row alive: measure full-length work
    return n_runs * n_steps / (time.perf_counter() - start)


def gymnasium_steps_per_second(n_envs: int = 50, n_steps: int = 400) -> float:
    """Simulated steps/s of Gymnasium CartPole-v1 stepped env by env (no policy cost at all)."""
    import gymnasium as gym

    envs = [gym.make("CartPole-v1") for _ in range(n_envs)]
    for i, env in enumerate(envs):
        env.reset(seed=i)
    start = time.perf_counter()
    for t in range(n_steps):
        for env in envs:
            _, _, terminated, truncated, _ = env.step(t % 2)
            if terminated or truncated:
                env.reset()
    return n_envs * n_steps / (time.perf_counter() - start)


def pibb_cma_run_seconds(n_rollouts: int = 1000) -> tuple[float, float]:
    """Seconds for one PI^BB-CMA cart-pole run of ``n_rollouts`` and its final mean-policy cost."""
    from coachlab.teaching.agents import AgentConfig, run_agent
    from coachlab.teaching.teachers import load_teacher

    task = make("cartpole")
    teacher, _ = load_teacher("cartpole")
    start = time.perf_counter()
    curves = run_agent(
        task,
        "pibb-cma",
        0.0,
        1,
        n_rollouts,
        config=AgentConfig(),
        teacher=teacher,
        rng=np.random.default_rng(0),
    )
    elapsed = time.perf_counter() - start
    final = curves.policy_cost[0][~np.isnan(curves.policy_cost[0])][-1]
    return elapsed, float(final)


def main() -> None:
    """Print the headless benchmark."""
    ours = batched_steps_per_second()
    ref = gymnasium_steps_per_second()
    print("headless cart-pole, 50 runs x 5000 steps, RBF(256) features + policy + dynamics")
    print(f"  coachlab batched : {ours:12,.0f} steps/s")
    print(f"  gymnasium loop   : {ref:12,.0f} steps/s (CartPole-v1 env.step one by one)")
    print(f"  ratio            : {ours / ref:12.1f}x   (target >= 20x)")
    seconds, final = pibb_cma_run_seconds()
    print(f"PI^BB-CMA, 1 run x 1000 rollouts: {seconds:.1f} s, final mean-policy cost {final:.0f}")


if __name__ == "__main__":
    main()
