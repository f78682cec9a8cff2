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

Also: ``SyncVectorEnv`` references, the pymunk backends, every part of a step on its own
(features, policy, physics), and "all cores": the same workloads in the experiments'
``WorkerPool`` (one process per core, each single-threaded, as ``coachlab experiment --jobs N``
runs; the compiled kernel uses no numba threads, see :func:`coachlab.teaching.fastkernel.driver`).

Absolute times on a shared 2-core box are noisy; each figure is the best of a few repeats.
``python -m coachlab.bench.headless`` prints the Simulation section (:mod:`.simulation`).
"""

from __future__ import annotations

import os

for _var in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy/numba start their pools (if not yet started)

import contextlib  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable, Iterator  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from coachlab.learners.features import RBFGrid  # noqa: E402
from coachlab.learners.policy import act  # noqa: E402
from coachlab.sims.base import FloatArray, Task  # noqa: E402
from coachlab.sims.registry import make  # noqa: E402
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


def task_weights(name: str, n_runs: int) -> np.ndarray:
    """Policy weights ``(n_runs, n_features, n_action)`` for a task's speed figures.

    The shipped teacher's weights where a task has them (the cart-pole: every row balances for
    the whole 5000 steps), small random weights (N(0, 0.01), seed 0) otherwise; the rows of a
    task are the same whatever ``n_runs``, so 1 and 50 runs do the same work per row.
    """
    path = teacher_file(name)
    if path.exists():
        return (
            _balancing_theta(n_runs)
            if name == "cartpole"
            else np.repeat(np.asarray(json.loads(path.read_text())["theta"])[None], n_runs, axis=0)
        )
    task = make(name)
    grid = RBFGrid.for_task(task.spec)
    one = np.random.default_rng(0).normal(0, 0.01, (1, grid.n_features, task.spec.n_action))
    return np.repeat(one, n_runs, axis=0)


def task_steps(name: str, backend: str, n_runs: int, min_steps: int) -> float:
    """Full rollouts of ``n_runs`` rows (:func:`run_batch`) until ``min_steps``; steps taken.

    Rollouts that fail early (the wedge's random weights) are run again, so a figure never
    rests on a few microseconds.
    """
    task = make(name)
    grid = RBFGrid.for_task(task.spec)
    theta = task_weights(name, n_runs)
    done, seed = 0.0, 0
    while done < min_steps:
        batch = run_batch(task, grid, theta, rng=np.random.default_rng(seed), backend=backend)
        done += float(batch.n_steps.sum())
        seed += 1
    return done


def task_steps_per_second(
    name: str, backend: str, n_runs: int = 20, repeats: int = 2, min_steps: int = 0
) -> Rate:
    """Steps/s of full-length rollouts of any task (features + policy + cost + dynamics).

    Args:
        name: Registered task.
        backend: "numpy" or "numba".
        n_runs: Rows per :func:`run_batch`.
        repeats: Timed repeats (the best counts).
        min_steps: Each repeat runs batches until it has taken at least this many steps.
    """
    task_steps(name, backend, 1, 1)  # compile / warm up
    return _best(lambda: task_steps(name, backend, n_runs, min_steps), repeats)


def physics_rate(name: str, backend: str, n_runs: int = 50, horizon: int = 2000,
                 repeats: int = 3) -> Rate:  # fmt: skip
    """Steps/s of a task's dynamics + failure test alone (no features, no policy, no cost).

    ``backend`` "numba" is the compiled loop (:func:`coachlab.teaching.fastkernel.physics`),
    "numpy" the batched ``task.step`` / ``task.is_failed`` on all rows at once. The action
    alternates between the bounds step by step (as the Gymnasium loop's ``t % 2``); a failed
    row restarts from its start state.
    """
    task = make(name)
    low, high = task.spec.bounds_arrays
    actions = np.stack([low, high])
    start = task.reset(n_runs, rng=np.random.default_rng(0))
    if backend == "numba":
        from coachlab.teaching import fastkernel

        physics = fastkernel.physics(task.algebra)
        physics(task.algebra.coeffs, start.copy(), actions, 2)
        return _best(lambda: physics(task.algebra.coeffs, start.copy(), actions, horizon), repeats)
    batch_actions = np.repeat(actions[:, None, :], n_runs, axis=1)
    return _best(
        _alternating(task, task.step, start, batch_actions, max(horizon // 10, 1)), repeats
    )


def _alternating(
    task: Task,
    step: Callable[[np.ndarray, np.ndarray], np.ndarray],
    start: np.ndarray,
    actions: np.ndarray,
    n_steps: int,
) -> Callable[[], float]:
    """A timed loop for :func:`_best`: ``n_steps`` of ``step`` on all rows of ``start``.

    The action alternates between ``actions[0]`` and ``actions[1]`` (each ``(n_runs,
    n_action)``), a failed row restarts from its ``start`` state, and the loop returns the
    row-steps it took.
    """

    def run() -> float:
        s = start.copy()
        for t in range(n_steps):
            s = step(s, actions[t % 2])
            dead = task.is_failed(s)
            if np.any(dead):
                s[dead] = start[dead]
        return float(start.shape[0] * n_steps)

    return run


def pymunk_rate(name: str, n_runs: int = 10, n_steps: int = 50, n_substeps: int | None = None,
                repeats: int = 2) -> Rate:  # fmt: skip
    """Steps/s of the pymunk backend of ``name`` ("cartpole" or "wedge"), physics only.

    The same alternating actions and restarts as :func:`physics_rate`; ``n_substeps`` None is the
    backend's default :class:`~coachlab.sims.pymunk_backend.SolverSettings`.
    """
    from coachlab.sims.pymunk_backend import PymunkCartPole, PymunkWedge, SolverSettings

    settings = SolverSettings() if n_substeps is None else SolverSettings(n_substeps=n_substeps)
    backend = (PymunkCartPole if name == "cartpole" else PymunkWedge)(settings=settings)
    task = make(name)
    low, high = task.spec.bounds_arrays
    actions = np.repeat(np.stack([low, high])[:, None, :], n_runs, axis=1)
    start = task.reset(n_runs, rng=np.random.default_rng(0))
    backend.step(start[:1], actions[0, :1])
    return _best(_alternating(task, backend.step, start, actions, n_steps), repeats)


def numpy_split(name: str, n_runs: int, n_steps: int = 200, repeats: int = 3) -> dict[str, float]:
    """Time per row-step [s] of the numpy batch path's parts: features, policy, physics.

    The loop of :func:`coachlab.teaching.episodes.run_batch`'s numpy path, each part timed on
    its own: features = ``task.observe`` + ``RBFGrid``; policy = ``act`` (dot product, clip);
    physics = ``task.step_cost`` + ``task.step`` + ``task.is_failed``. Failed rows restart (so
    the batch keeps ``n_runs`` rows). The best repeat per part.
    """
    task = make(name)
    grid = RBFGrid.for_task(task.spec)
    theta = task_weights(name, n_runs)
    low, high = task.spec.action_bounds
    start = task.reset(n_runs, rng=np.random.default_rng(0))
    best = {"features": np.inf, "policy": np.inf, "physics": np.inf}
    clock = time.process_time
    for _ in range(repeats):
        spent = dict.fromkeys(best, 0.0)
        s = start.copy()
        for _ in range(n_steps):
            t0 = clock()
            feats = grid(task.observe(s))
            t1 = clock()
            actions = act(feats, theta, low, high)
            t2 = clock()
            task.step_cost(s, actions)
            s = task.step(s, actions)
            dead = task.is_failed(s)
            t3 = clock()
            if np.any(dead):
                s[dead] = start[dead]
            spent["features"] += t1 - t0
            spent["policy"] += t2 - t1
            spent["physics"] += t3 - t2
        for part, seconds in spent.items():
            best[part] = min(best[part], seconds / (n_steps * n_runs))
    return best


def compiled_split(name: str, n_obs: int = 20_000, repeats: int = 3) -> dict[str, float]:
    """Time per row-step [s] of the compiled kernel's parts: features, policy, physics.

    Features: the kernel's own ``fastkernel._features`` on ``n_obs`` observations of a numpy
    rollout; policy: its ``_dot`` and the clip, on those features; physics: the task's compiled
    ``step`` + ``failed`` loop (:func:`coachlab.teaching.fastkernel.physics`). Each in a small
    compiled loop here (no equation of its own: it calls the kernel's functions).
    """
    features_loop, policy_loop = _compiled_loops()
    task = make(name)
    grid = RBFGrid.for_task(task.spec)
    theta = task_weights(name, 1)[0]
    low, high = task.spec.bounds_arrays
    observations = policy_observations(name, n_obs)
    centres, n_centres, widths = grid.padded_centres, grid.n_centres_array, grid.width_array
    periods = grid.period_array
    # The policy cycles over a few feature vectors, so that they stay in cache as the kernel's
    # one feature vector does (a table of n_obs of them would measure memory instead).
    feats = grid(observations[:POLICY_FEATURE_ROWS])
    features_loop(observations[:2], centres, n_centres, widths, periods)
    policy_loop(feats, theta, low, high, 2)
    f_rate = _best(
        lambda: features_loop(observations, centres, n_centres, widths, periods), repeats
    )
    p_rate = _best(lambda: policy_loop(feats, theta, low, high, n_obs), repeats)
    physics = physics_rate(name, "numba", repeats=repeats)
    return {"features": 1 / f_rate[1], "policy": 1 / p_rate[1], "physics": 1 / physics[1]}


def policy_observations(name: str, n_obs: int) -> FloatArray:
    """``(n_obs, n_observed)`` observations the task's speed-figure policy meets (numpy rollout).

    64 rows of :func:`task_weights` stepped together; failed rows restart.
    """
    task = make(name)
    grid = RBFGrid.for_task(task.spec)
    rows = task_weights(name, 64)
    states = start = task.reset(64, rng=np.random.default_rng(0))
    obs = []
    for _ in range(n_obs // 64 + 1):
        states = task.step(states, act(grid(task.observe(states)), rows, *task.spec.action_bounds))
        dead = task.is_failed(states)
        states[dead] = start[dead]
        obs.append(task.observe(states))
    return np.ascontiguousarray(np.concatenate(obs)[:n_obs], dtype=np.float64)


def compiled_wrap_cost(name: str, n_obs: int = 20_000, repeats: int = 3) -> tuple[float, float]:
    """Compiled features per call [s]: the task's periodic grid, and the same grid unwrapped.

    The kernel's ``fastkernel._features`` on the same observations and centres, once with the
    grid's periods and once with every period 0 (no distance wrapped), alternating, each the
    best of ``repeats``: what wrapping the periodic distances (``ops.wrap_period`` per centre)
    adds to a features call. A wrap that calls the C library's ``fmod`` per centre made the
    pendulum's features 1.2-1.7 times the unwrapped ones (commit f00e3e9).
    """
    features_loop, _ = _compiled_loops()
    grid = RBFGrid.for_task(make(name).spec)
    observations = policy_observations(name, n_obs)
    args = (grid.padded_centres, grid.n_centres_array, grid.width_array)
    periods = {"wrapped": grid.period_array, "plain": np.zeros_like(grid.period_array)}
    features_loop(observations[:2], *args, periods["wrapped"])
    best = {"wrapped": 0.0, "plain": 0.0}
    for _ in range(repeats):
        for key, p in periods.items():
            rate = _best(lambda p=p: features_loop(observations, *args, p), 1)[1]
            best[key] = max(best[key], rate)
    return 1 / best["wrapped"], 1 / best["plain"]


#: Feature vectors the compiled policy timing cycles over (:func:`compiled_split`).
POLICY_FEATURE_ROWS = 16
_LOOPS: list[Any] = []


def _compiled_loops() -> tuple[Any, Any]:
    """Compiled timing loops over the kernel's feature and policy functions (built once)."""
    if not _LOOPS:
        import numba

        from coachlab.teaching.fastkernel import _dot, _features

        @numba.njit  # type: ignore[misc]
        def features_loop(obs, centres, n_centres, widths, periods):  # type: ignore[no-untyped-def]
            n_obs, n_dims = obs.shape
            n_f = 1
            for d in range(n_dims):
                n_f *= n_centres[d]
            fac = np.empty((n_dims, centres.shape[1]))
            work = np.empty((2, n_f))
            sizes = np.empty(n_dims, dtype=np.int64)
            f = np.empty(n_f)  # one buffer, as in the kernel's row loop
            acc = 0.0
            for t in range(n_obs):
                _features(obs[t], centres, n_centres, widths, periods, fac, work, sizes, f)
                acc += f[0]
            return float(n_obs) + 0.0 * acc

        @numba.njit  # type: ignore[misc]
        def policy_loop(feats, theta, low, high, n_steps):  # type: ignore[no-untyped-def]
            acc = 0.0
            for t in range(n_steps):
                f = feats[t % feats.shape[0]]
                for j in range(theta.shape[1]):
                    acc += min(max(_dot(f, theta, j), low[j]), high[j])
            return float(n_steps) + 0.0 * acc

        _LOOPS.extend((features_loop, policy_loop))
    return _LOOPS[0], _LOOPS[1]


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


def gymnasium_policy_loop(n_envs: int, *, vector: bool = False) -> Callable[[int], float]:
    """``run(n_steps) -> steps`` of Gymnasium CartPole-v1 driven by the RBF(256) linear policy.

    The policy is coachlab's cart-pole policy (the shipped teacher's weights) through the
    repository's own numpy code: ``RBFGrid`` features of the observation, ``act``, and the sign
    of the force picks Gymnasium's discrete push. ``vector`` False: ``n_envs`` envs stepped one
    at a time, the policy per env (what a Gymnasium user writes first); True:
    ``gymnasium.vector.SyncVectorEnv`` of ``n_envs`` envs, the policy once per step on all
    their observations (autoreset). The envs are made here, outside any timing.
    """
    import gymnasium as gym

    task = make("cartpole")
    grid = RBFGrid.for_task(task.spec)
    low, high = task.spec.bounds_arrays
    if vector:
        theta_all = _balancing_theta(n_envs)
        venv = gym.vector.SyncVectorEnv([lambda: gym.make("CartPole-v1") for _ in range(n_envs)])
        batch = [venv.reset(seed=0)[0]]

        def run_vector(n_steps: int) -> float:
            for _ in range(n_steps):
                force = act(grid(batch[0].astype(np.float64)), theta_all, low, high)[:, 0]
                batch[0] = venv.step((force > 0.0).astype(np.int64))[0]
            return float(n_envs * n_steps)

        return run_vector
    theta = _balancing_theta(1)[0]
    envs = [gym.make("CartPole-v1") for _ in range(n_envs)]
    obs = [env.reset(seed=i)[0] for i, env in enumerate(envs)]

    def run(n_steps: int) -> float:
        for _ in range(n_steps):
            for i, env in enumerate(envs):
                force = act(grid(obs[i][None].astype(np.float64)), theta, low, high)[0, 0]
                obs[i], _, terminated, truncated, _ = env.step(int(force > 0.0))
                if terminated or truncated:
                    obs[i] = env.reset()[0]
        return float(n_envs * n_steps)

    return run


def gymnasium_policy_steps_per_second(
    n_envs: int = 50, n_steps: int = 100, repeats: int = 3, *, vector: bool = False
) -> Rate:
    """Steps/s of :func:`gymnasium_policy_loop` (one env at a time, or ``SyncVectorEnv``)."""
    loop = gymnasium_policy_loop(n_envs, vector=vector)
    loop(2)
    return _best(lambda: loop(n_steps), repeats)


def gymnasium_vector_steps_per_second(
    n_envs: int = 50, n_steps: int = 400, repeats: int = 3
) -> Rate:
    """Steps/s of ``gymnasium.vector.SyncVectorEnv`` of CartPole-v1, physics only (autoreset)."""
    import gymnasium as gym

    envs = gym.vector.SyncVectorEnv([lambda: gym.make("CartPole-v1") for _ in range(n_envs)])
    envs.reset(seed=0)

    def run() -> float:
        for t in range(n_steps):
            envs.step(np.full(n_envs, t % 2))
        return float(n_envs * n_steps)

    return _best(run, repeats)


def worker_steps(
    kind: str, args: tuple[Any, ...], seconds: float, barrier: Any = None
) -> tuple[float, float, float, float]:
    """In a worker: run workload ``kind`` for about ``seconds``; (steps, start, end, CPU s).

    The workload is built and warmed up first, then the worker waits at ``barrier`` (when
    given) so that all workers start together. ``start`` and ``end`` are ``time.monotonic()``
    (one clock for every process on the machine), so the parent can take the pool's steps over
    the span they covered; the CPU seconds are this process's over the same span.
    """
    with single_threaded():
        repeat = _workload(kind, args)
        repeat(warm=True)
        if barrier is not None:
            barrier.wait(timeout=120)
        start, cpu = time.monotonic(), time.process_time()
        steps = repeat()  # at least one repeat, however short ``seconds``
        while time.monotonic() - start < seconds:
            steps += repeat()
        return steps, start, time.monotonic(), time.process_time() - cpu


def _workload(kind: str, args: tuple[Any, ...]) -> Callable[..., float]:
    """``repeat(warm=False) -> steps``: one repeat of a measurement, set up once."""
    if kind == "task":
        name, backend, n_runs, min_steps = args

        def task(warm: bool = False) -> float:
            return task_steps(name, backend, 1 if warm else n_runs, 1 if warm else min_steps)

        return task
    if kind in ("gym", "gym-vector"):
        n_envs, n_steps = args
        loop = gymnasium_policy_loop(n_envs, vector=kind == "gym-vector")

        def gym_(warm: bool = False) -> float:
            return loop(2 if warm else n_steps)

        return gym_
    raise ValueError(f"unknown workload {kind!r}")


@contextlib.contextmanager
def worker_pool(workers: int) -> Iterator[Callable[[str, tuple[Any, ...], float], Rate]]:
    """The experiments' ``WorkerPool`` of ``workers`` processes, as a measuring function.

    Yields ``measure(kind, args, seconds) -> (steps per wall second, steps per CPU second x
    workers)``: each worker sets the workload up, warms it, waits for the others, then runs it
    for about ``seconds``. The first figure is the steps of all workers over the span from the
    first start to the last end, i.e. what ``coachlab experiment --jobs N`` got from N cores
    on this machine just now; the second is the workers' steps per CPU second of their own,
    times the workers: what N cores deliver when nothing else runs on them.
    """
    from multiprocessing import get_context

    from coachlab.teaching.experiments.executors import WorkerPool

    with get_context("spawn").Manager() as manager, WorkerPool(workers) as pool:

        def measure(kind: str, args: tuple[Any, ...], seconds: float) -> Rate:
            barrier = manager.Barrier(workers)
            futures = [pool.submit(worker_steps, kind, args, seconds, barrier)
                       for _ in range(workers)]  # fmt: skip
            done = [f.result() for f in futures]
            span = max(d[2] for d in done) - min(d[1] for d in done)
            steps = sum(d[0] for d in done)
            return steps / span, workers * steps / sum(d[3] for d in done)

        yield measure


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
    """Print the Simulation section, measured now (``--only simulation`` stores the same)."""
    from coachlab.bench import simulation
    from coachlab.bench.report import render_section

    print(render_section("simulation", simulation.run(quick=False)))


if __name__ == "__main__":
    main()
