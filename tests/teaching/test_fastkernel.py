"""The compiled driver computes the numpy kernel's bits, for every task in the registry.

The two paths share only the task algebra (sims/); the learner side - RBF features, policy,
eq. 12-13, credit window, COACH - is written twice (batched numpy in coachlab.learners, one row
in teaching/fastkernel.py), and these tests pin the two to bit-identical results over
full-length episodes (5000 steps for the cart-pole).
"""

import json

import numpy as np
import pytest

from coachlab.learners.coach import Coach, CoachConfig, StepAdaptation
from coachlab.learners.credit import CreditAssigner
from coachlab.learners.features import RBFGrid
from coachlab.sims.registry import make, task_names
from coachlab.teaching.episodes import Inputs, TeacherRun, run_batch
from coachlab.teaching.teachers import load_teacher, teacher_file

pytest.importorskip("numba")

N_ROWS = 3


def _start_theta(name, grid, n_action):
    """Weights that last the whole episode (plus noise): the shipped cart-pole teacher, a least-
    squares fit of the wedge's expert on its feature box, small noise for the tasks that never
    fail."""
    rng = np.random.default_rng(5)
    if name == "cartpole":
        theta = np.asarray(json.loads(teacher_file("cartpole").read_text())["theta"])
    elif name == "wedge":
        task = make(name)
        obs = rng.uniform(grid.low, grid.high, size=(4000, len(grid.low)))
        theta = np.linalg.lstsq(grid(obs), task.expert_actions(obs), rcond=None)[0]
    else:
        theta = np.zeros((grid.n_features, n_action))
    return np.repeat(theta[None], N_ROWS, axis=0) + rng.normal(0, 0.05, (N_ROWS, *theta.shape))


def _run(name, backend, *, kind, delayed, learn=True, inputs=None, normalised=False, adapt=None):
    task = make(name)
    grid = RBFGrid.for_task(task.spec)
    low, high = task.spec.action_bounds
    theta0 = _start_theta(name, grid, task.spec.n_action)
    coach = teacher = None
    if learn:
        credit = CreditAssigner.uniform() if delayed else CreditAssigner.immediate()
        config = CoachConfig(credit=credit, normalised_model=normalised, step_adaptation=adapt)
        coach = Coach(config, theta0, low, high)
    if kind is not None:
        policy, _ = load_teacher(name, kind)
        teacher = TeacherRun(policy, np.full(N_ROWS, 0.3), np.full(N_ROWS, 0.2), 5 * delayed)
    batch = run_batch(
        task,
        grid,
        theta0,
        rng=np.random.default_rng(1),
        coach=coach,
        teacher=teacher,
        inputs=inputs,
        backend=backend,
    )
    return batch, coach


def _assert_same(a, b):
    (ba, ca), (bb, cb) = a, b
    np.testing.assert_array_equal(ba.n_steps, bb.n_steps)
    np.testing.assert_array_equal(ba.failed, bb.failed)
    np.testing.assert_array_equal(ba.n_feedback, bb.n_feedback)
    np.testing.assert_array_equal(ba.costs, bb.costs)
    if ca is not None:
        np.testing.assert_array_equal(ca.theta, cb.theta)
        np.testing.assert_array_equal(ca.psi, cb.psi)
        np.testing.assert_array_equal(ca.n_corrections, cb.n_corrections)
        np.testing.assert_array_equal(ca.gain, cb.gain)
        np.testing.assert_array_equal(ca.sign, cb.sign)


@pytest.mark.parametrize("name", task_names())
@pytest.mark.parametrize("kind,delayed", [("auto", False), ("expert", True)])
def test_compiled_equals_numpy_with_coach_and_teacher_over_full_episodes(name, kind, delayed):
    a = _run(name, "numpy", kind=kind, delayed=delayed)
    b = _run(name, "numba", kind=kind, delayed=delayed)
    _assert_same(a, b)
    batch, coach = a
    assert batch.n_steps.max() == make(name).spec.max_steps, "a full-length episode"
    assert batch.n_feedback.min() > 0 and np.all(coach.n_corrections == batch.n_feedback)


@pytest.mark.parametrize("name", task_names())
def test_compiled_equals_numpy_with_the_normalised_human_model(name):
    a = _run(name, "numpy", kind="expert", delayed=True, normalised=True)
    b = _run(name, "numba", kind="expert", delayed=True, normalised=True)
    _assert_same(a, b)
    # The option is live: the paper's step gives other weights.
    assert not np.array_equal(a[1].psi, _run(name, "numpy", kind="expert", delayed=True)[1].psi)


@pytest.mark.parametrize("name", task_names())
def test_compiled_equals_numpy_with_step_adaptation(name):
    adapt = StepAdaptation()
    a = _run(name, "numpy", kind="expert", delayed=True, normalised=True, adapt=adapt)
    b = _run(name, "numba", kind="expert", delayed=True, normalised=True, adapt=adapt)
    _assert_same(a, b)
    # The rule is live: some step factors left 1, and the weights differ from COACH's.
    assert a[1].gain.min() < 1.0
    plain = _run(name, "numpy", kind="expert", delayed=True, normalised=True)[1]
    assert not np.array_equal(a[1].theta, plain.theta)


@pytest.mark.parametrize("name", task_names())
def test_compiled_equals_numpy_without_learning(name):
    _assert_same(
        _run(name, "numpy", kind=None, delayed=False, learn=False),
        _run(name, "numba", kind=None, delayed=False, learn=False),
    )


@pytest.mark.parametrize("name", task_names())
def test_compiled_equals_numpy_with_scripted_corrections_and_actions(name):
    task = make(name)
    horizon, n_a = task.spec.max_steps, task.spec.n_action
    rng = np.random.default_rng(9)
    h = rng.choice([-1.0, 0.0, 0.0, 0.0, 1.0], size=(horizon, N_ROWS, 2, n_a))
    low, high = task.spec.action_bounds
    actions = rng.uniform(low, high, size=(horizon, N_ROWS, n_a))
    for inputs in (Inputs(h=h), Inputs(h=h, actions=actions)):
        a = _run(name, "numpy", kind=None, delayed=True, inputs=inputs)
        b = _run(name, "numba", kind=None, delayed=True, inputs=inputs)
        _assert_same(a, b)
        assert a[0].n_feedback.sum() > 0


@pytest.mark.parametrize(
    "grid",
    [
        RBFGrid.for_task(make("pendulum").spec),  # periodic in theta
        RBFGrid((-1.0, -np.pi, 0.0), (1.0, np.pi, 3.0), (3, 5, 2), (None, 2 * np.pi, None)),
        RBFGrid((0.0,), (3.0,), (3,), (3.0,)),
    ],
)
def test_compiled_features_are_the_grids_bits_on_periodic_grids(grid):
    from coachlab.teaching.fastkernel import _features

    rng = np.random.default_rng(3)
    n_obs = len(grid.low)
    obs = rng.uniform(np.array(grid.low) - 7.0, np.array(grid.high) + 7.0, size=(2000, n_obs))
    # The wrap's own edges: both ends of a period, a hair inside them, half a period past.
    edges = [grid.low[0], grid.high[0], np.nextafter(grid.high[0], 0), grid.low[0] + 1e-12]
    obs[: len(edges), 0] = edges
    obs[len(edges), 0] = grid.high[0] + 0.5 * (grid.high[0] - grid.low[0])
    expected = grid(obs)
    fac = np.empty(grid.padded_centres.shape)
    work = np.empty((2, grid.n_features))
    sizes = np.empty(n_obs, dtype=np.int64)
    f = np.empty(grid.n_features)
    for r in range(obs.shape[0]):
        _features(
            obs[r], grid.padded_centres, grid.n_centres_array, grid.width_array,
            grid.period_array, fac, work, sizes, f,
        )  # fmt: skip
        np.testing.assert_array_equal(f, expected[r])


@pytest.mark.parametrize("period", [2 * np.pi, 3.0, 0.1])
def test_compiled_wrap_period_is_numpys_at_every_edge_of_its_shortcuts(period):
    # The compiled wrap skips fmod for a = period / 2 - x in [0, p), [p, 2p) and (-p, 0): the
    # edges of those ranges, a hair either side, far outside, and the non-finite values.
    import numba

    from coachlab.sims import ops
    from coachlab.teaching import fastkernel

    assert fastkernel.READY  # imported: the compiled helpers are registered
    compiled = numba.njit(lambda x, p: ops.wrap_period(x, p))
    half = 0.5 * period
    edges = [0.0, -0.0, period, 2.0 * period, -period, -2.0 * period, 3.0 * period]
    a = [np.nextafter(e, d) for e in edges for d in (-np.inf, np.inf)] + edges
    x = [half - v for v in a] + [half, -half, np.inf, -np.inf, np.nan, 1e300, -1e300]
    x += list(np.random.default_rng(4).uniform(-5 * period, 5 * period, 2000))
    with np.errstate(invalid="ignore"):  # inf - inf
        expected = ops.wrap_period(np.array(x), period)
    got = np.array([compiled(v, period) for v in x])
    np.testing.assert_array_equal(got, expected)
    assert np.all(np.signbit(got[np.isfinite(got)]) == np.signbit(expected[np.isfinite(got)]))


def test_numba_backend_refuses_a_python_callable_teacher():
    task = make("pendulum")
    grid = RBFGrid.for_task(task.spec)
    low, high = task.spec.action_bounds
    coach = Coach(CoachConfig(), np.zeros((1, grid.n_features, 1)), low, high)
    run = TeacherRun(lambda obs, feats: np.zeros((obs.shape[0], 1)), np.ones(1), np.zeros(1))
    with pytest.raises(ValueError, match="arbitrary Python callable"):
        rng = np.random.default_rng(0)
        run_batch(task, grid, None, rng=rng, coach=coach, teacher=run, backend="numba")


_RACE = """
import sys, threading
from coachlab.sims.registry import make
from coachlab.teaching.compiled import is_warm

task = make("cartpole")
importer = threading.Thread(target=__import__, args=("coachlab.teaching.fastkernel",))
importer.start()
seen_half_made = 0
while importer.is_alive():
    module = sys.modules.get("coachlab.teaching.fastkernel")
    if module is not None and not hasattr(module, "is_compiled"):
        seen_half_made += 1
    assert is_warm(task) is False  # raised AttributeError on a half-imported module
importer.join()
assert is_warm(task) is False  # imported, but nothing compiled yet
print(seen_half_made)
"""


def test_is_warm_while_another_thread_imports_the_kernel_module():
    """The server warms kernels in a thread while sessions tick: asking whether the kernel is
    warm during that import must say no, not raise (the crash that stalled live sessions)."""
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-c", _RACE], capture_output=True, text=True, timeout=300, check=False
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert int(out.stdout.split()[-1]) > 0  # the window was really hit: the test can fail


@pytest.mark.parametrize("name", task_names())
@pytest.mark.parametrize("n_rows", [1, 6, 11])
def test_rows_that_only_act_run_four_at_a_time_with_the_same_bits(name, n_rows):
    # The plain loop (no teacher, no learning) runs rows in lanes of four and refills a lane
    # when its row ends: rows that fail at different steps, and row counts that are not a
    # multiple of four, must give what the numpy reference gives row by row.
    task = make(name)
    grid = RBFGrid.for_task(task.spec)
    rng = np.random.default_rng(7)
    base = _start_theta(name, grid, task.spec.n_action)[:1]
    # Scaled copies of a policy that lasts (negative scales fail at once, small ones soon), plus
    # noise for the tasks whose start weights are zero.
    scale = np.linspace(-0.5, 1.0, n_rows)[:, None, None]
    theta = base * scale + rng.normal(0.0, 0.5, (n_rows, *base.shape[1:])) * np.abs(scale)
    out = {}
    for backend in ("numpy", "numba"):
        out[backend] = run_batch(task, grid, theta, rng=np.random.default_rng(3), backend=backend)
    a, b = out["numpy"], out["numba"]
    np.testing.assert_array_equal(a.n_steps, b.n_steps)
    np.testing.assert_array_equal(a.failed, b.failed)
    np.testing.assert_array_equal(a.costs, b.costs)
    if name == "cartpole" and n_rows == 11:
        assert len(set(a.n_steps.tolist())) > 2, "rows must end at different steps"


_WARM = """
from coachlab.sims.registry import make, task_names
from coachlab.teaching.compiled import is_warm
from coachlab.teaching.episodes import warm_kernel

for name in task_names():
    task = make(name)
    if warm_kernel(task):
        assert is_warm(task), name
print("warm")
"""


def test_warm_kernel_leaves_the_live_sessions_row_loop_compiled():
    """What the server's warming does must make :func:`is_warm` true, or every live session
    keeps stepping with numpy (it did: only the acting loop was compiled)."""
    import subprocess
    import sys

    pytest.importorskip("numba")
    out = subprocess.run(
        [sys.executable, "-c", _WARM], capture_output=True, text=True, timeout=600, check=False
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "warm"
