"""``import coachlab`` alone registers the coachlab/*-v0 Gymnasium environments."""

import subprocess
import sys


def test_import_coachlab_registers_the_envs_in_a_fresh_interpreter() -> None:
    code = (
        "import sys, gymnasium\n"
        "assert not any(k.startswith('coachlab/') for k in gymnasium.registry)\n"
        "import coachlab\n"
        "assert 'coachlab.sims.cartpole' not in sys.modules, 'registration must stay lazy'\n"
        "env = gymnasium.make('coachlab/CartPole-v0')\n"
        "obs, _ = env.reset(seed=0)\n"
        "print(sorted(k for k in gymnasium.registry if k.startswith('coachlab/')), obs.shape)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    ).stdout
    assert "coachlab/Arm3DoF-v0" in out and "coachlab/CartPole-v0" in out
    assert "coachlab/Pendulum-v0" in out and "coachlab/Wedge-v0" in out
    assert out.strip().endswith("(4,)")
