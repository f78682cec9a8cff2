"""Headless and live-tick speed, as ratios measured in one run, single-threaded on both sides.

Cart-pole against Gymnasium CartPole-v1 stepped one env at a time (what a Gymnasium user writes),
two comparisons, each like for like:

- (a) full rollout: RBF(256) features + the linear policy + dynamics on both sides. Gymnasium's
  loop evaluates the same policy (the shipped teacher's weights) per env and step with this
  repository's numpy feature and policy code (``RBFGrid``, ``act``; its sign picks the discrete
  push); ours is ``run_batch`` (numpy batch and compiled rows).
- (b) physics only: Gymnasium ``env.step`` (with resets) vs our compiled dynamics and failure
  test alone (:func:`coachlab.teaching.fastkernel.physics`, no features, no policy).

Single-threaded means one core: ``NUMBA_NUM_THREADS=1`` and the BLAS/OpenMP pools limited to one
thread (threadpoolctl when installed, the environment variables otherwise); the compiled row loop
runs its rows one after another on one core anyway. Every figure is given per wall second and per
CPU second of the process; the ratios are taken per CPU second (per core: on a shared box the
wall clock also counts the time other processes had the core), and CPU <= wall confirms one
thread.

Also: every task's compiled and numpy steps/s (the compiled path covers all four tasks), and a
live cart-pole ``TeachingSession`` tick (``handle(Tick())``: one kernel step, the frame and the
publish effect) in microseconds of session work, with numpy and with compiled steps.

Absolute times on a shared 2-core box are noisy; each figure is the best of a few repeats.
``python -m coachlab.bench.headless``.
"""

from __future__ import annotations

import os

for _var in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy/numba start their pools (if not yet started)

import contextlib  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable, Iterator  # noqa: E402

import numpy as np  # noqa: E402

from coachlab.learners.features import RBFGrid  # noqa: E402
from coachlab.learners.policy import act  # noqa: E402
from coachlab.sims.registry import make, task_names  # noqa: E402
from coachlab.teaching.episodes import run_batch  # noqa: E402
from coachlab.teaching.teachers import teacher_file  # noqa: E402

Rate = tuple[float, float]
"""A measured speed: (steps per wall second, steps per CPU second) of the best repeat."""


@contextlib.contextmanager
def single_threaded() -> Iterator[None]:
    """Limit numpy's BLAS/OpenMP pools to one thread for the block (threadpoolctl if present)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # the environment variables above already asked for one thread
        yield
        return
    with threadpool_limits(limits=1):
        yield


def _best(run: Callable[[], float], repeats: int) -> Rate:
    """Best steps/s of ``repeats`` calls of ``run`` (which returns the steps it took)."""
    best: Rate = (0.0, 0.0)
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        n = run()
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        if n / cpu > best[1]:
            best = (n / wall, n / cpu)
    return best


def _balancing_theta(n_runs: int) -> np.ndarray:
    """The shipped teacher's weights: every row balances for the whole 5000 steps."""
    theta = np.asarray(json.loads(teacher_file("cartpole").read_text())["theta"])
    return np.repeat(theta[None], n_runs, axis=0)


def batched_steps_per_second(backend: str, n_runs: int = 50, repeats: int = 3) -> Rate:
    """Steps/s of ``run_batch`` (features + policy + dynamics), ``n_runs`` 5000-step rollouts."""
    task = make("cartpole")
    grid = RBFGrid.for_task(task.spec)
    theta = _balancing_theta(n_runs)
    run_batch(task, grid, theta[:2], rng=np.random.default_rng(0), max_steps=5, backend=backend)

    def run() -> float:
        batch = run_batch(task, grid, theta, rng=np.random.default_rng(0), backend=backend)
        return float(batch.n_steps.sum())

    return _best(run, repeats)


def physics_steps_per_second(n_runs: int = 50, horizon: int = 20_000, repeats: int = 3) -> Rate:
    """Steps/s of the compiled cart-pole dynamics + failure test alone (no features, no policy).

    The push alternates between the force bounds step by step, as the Gymnasium loop's
    ``t % 2`` does; a failed row restarts from its start state.
    """
    from coachlab.teaching import fastkernel

    task = make("cartpole")
    low, high = task.spec.bounds_arrays
    actions = np.stack([low, high])
    physics = fastkernel.physics(task.algebra)
    states = task.reset(n_runs, rng=np.random.default_rng(0))
    physics(task.algebra.coeffs, states.copy(), actions, 2)
    return _best(lambda: physics(task.algebra.coeffs, states.copy(), actions, horizon), repeats)


def task_steps_per_second(name: str, backend: str, n_runs: int = 20, repeats: int = 2) -> Rate:
    """Steps/s of full-length rollouts of any task (small random weights; failures end early)."""
    task = make(name)
    grid = RBFGrid.for_task(task.spec)
    theta = np.random.default_rng(0).normal(0, 0.01, (n_runs, grid.n_features, task.spec.n_action))
    run_batch(task, grid, theta[:1], rng=np.random.default_rng(0), max_steps=2, backend=backend)

    def run() -> float:
        batch = run_batch(task, grid, theta, rng=np.random.default_rng(0), backend=backend)
        return float(batch.n_steps.sum())

    return _best(run, repeats)


def live_tick_microseconds(backend: str, n_ticks: int = 3000, repeats: int = 3) -> Rate:
    """Session work of one cart-pole ``TeachingSession`` tick [us]: (wall, CPU), best repeat."""
    from coachlab.teaching.episodes import warm_kernel
    from coachlab.teaching.events import Tick
    from coachlab.teaching.session import SessionConfig, TeachingSession

    session = TeachingSession(SessionConfig(seed=0), backend=backend)
    if backend == "numba":
        warm_kernel(session.task)
    tick = Tick()
    for _ in range(100):
        session.handle(tick)

    def run() -> float:
        for _ in range(n_ticks):
            session.handle(tick)
        return float(n_ticks)

    per_wall, per_cpu = _best(run, repeats)
    return 1e6 / per_wall, 1e6 / per_cpu


def gymnasium_steps_per_second(n_envs: int = 50, n_steps: int = 400, repeats: int = 3) -> Rate:
    """Steps/s of Gymnasium CartPole-v1 stepped env by env, physics only (no policy cost)."""
    import gymnasium as gym

    envs = [gym.make("CartPole-v1") for _ in range(n_envs)]
    for i, env in enumerate(envs):
        env.reset(seed=i)

    def run() -> float:
        for t in range(n_steps):
            for env in envs:
                _, _, terminated, truncated, _ = env.step(t % 2)
                if terminated or truncated:
                    env.reset()
        return float(n_envs * n_steps)

    return _best(run, repeats)


def gymnasium_policy_steps_per_second(
    n_envs: int = 50, n_steps: int = 100, repeats: int = 3
) -> Rate:
    """Steps/s of Gymnasium CartPole-v1 env by env with the RBF(256) linear policy per step.

    The policy is coachlab's cart-pole policy (the shipped teacher's weights) through the
    repository's own numpy code, one env at a time: ``RBFGrid`` features of the observation,
    ``act``, and the sign of the force picks Gymnasium's discrete push.
    """
    import gymnasium as gym

    task = make("cartpole")
    grid = RBFGrid.for_task(task.spec)
    theta = _balancing_theta(1)[0]
    low, high = task.spec.bounds_arrays
    envs = [gym.make("CartPole-v1") for _ in range(n_envs)]
    obs = [env.reset(seed=i)[0] for i, env in enumerate(envs)]

    def run() -> float:
        for _ in range(n_steps):
            for i, env in enumerate(envs):
                force = act(grid(obs[i][None].astype(np.float64)), theta, low, high)[0, 0]
                obs[i], _, terminated, truncated, _ = env.step(int(force > 0.0))
                if terminated or truncated:
                    obs[i] = env.reset()[0]
        return float(n_envs * n_steps)

    return _best(run, repeats)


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


def _line(label: str, rate: Rate, ref: Rate | None = None, note: str = "") -> str:
    ratio = f"   ratio {rate[1] / ref[1]:6.1f}x" if ref is not None else " " * 17
    return (
        f"  {label:28s}: {rate[1]:12,.0f} steps/CPU-s ({rate[0]:12,.0f} steps/wall-s){ratio}{note}"
    )


def main() -> None:
    """Print the headless benchmark."""
    with single_threaded():
        _main()


def _main() -> None:
    print("headless cart-pole, single-threaded on both sides; ratios per CPU second (per core)")
    print("(a) like for like, full rollout: RBF(256) features + linear policy + dynamics")
    gym_policy = gymnasium_policy_steps_per_second()
    print(_line("gymnasium + numpy policy", gym_policy, note="  (CartPole-v1 env by env)"))
    print(_line("coachlab numpy, 50 x 5000", batched_steps_per_second("numpy"), gym_policy))
    try:
        fast = batched_steps_per_second("numba")
    except ValueError as exc:
        print(f"  coachlab compiled: unavailable ({exc})")
        return
    print(_line("coachlab compiled, 50 x 5000", fast, gym_policy, "  per core (target 40x)"))
    print("(b) physics only: dynamics + failure test, no features, no policy")
    gym_physics = gymnasium_steps_per_second()
    print(_line("gymnasium env.step", gym_physics, note="  (CartPole-v1 env by env)"))
    print(_line("coachlab compiled dynamics", physics_steps_per_second(), gym_physics))
    print(
        f"(mixed, not like for like: compiled full rollout / gymnasium physics only = "
        f"{fast[1] / gym_physics[1]:.1f}x, the figure issue 9 first quoted)"
    )
    print("every task, 20 runs, full-length rollouts (steps per CPU second):")
    for name in task_names():
        compiled, numpy_ = (task_steps_per_second(name, b)[1] for b in ("numba", "numpy"))
        print(f"  {name:9s} compiled {compiled:12,.0f}   numpy {numpy_:10,.0f}")
    print("live cart-pole TeachingSession tick (session work per tick, target <= 20 us):")
    for backend in ("numpy", "numba"):
        wall, cpu = live_tick_microseconds(backend)
        print(f"  {backend:6s} steps   : {cpu:7.1f} us CPU ({wall:7.1f} us wall)")
    seconds, final = pibb_cma_run_seconds()
    print(f"PI^BB-CMA, 1 run x 1000 rollouts: {seconds:.1f} s, final mean-policy cost {final:.0f}")


if __name__ == "__main__":
    main()
