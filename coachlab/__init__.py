"""coachlab: teach simulated robots by human corrective feedback (COACH, policy search, hybrids).

Importing the package registers the ``coachlab/*-v0`` Gymnasium environments (Gymnasium's
convention for third-party envs), so ``gymnasium.make("coachlab/CartPole-v0")`` works after
``import coachlab``. The registrations name their entry point as a string: a task's module is
only imported when an environment is made.
"""

__version__ = "0.2.0"


def register_envs() -> None:
    """Register the coachlab environments with Gymnasium (idempotent; a no-op without it)."""
    try:
        from coachlab.sims.gym import register_envs as register
    except ImportError:  # gymnasium is not installed: nothing to register
        return
    register()


register_envs()
