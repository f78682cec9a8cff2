"""Run an experiment's blocks on a Ray cluster (optional extra ``coachlab[ray]``).

Each block is one Ray task calling :func:`~coachlab.teaching.experiments.blocks.run_block`;
blocks carry their own random streams, so the results are bit-for-bit those of the local process
pool for the same spec and seed. Progress is reported per finished block (a block is
``block_runs`` runs); the stop token is polled every ``poll_s`` and cancels the tasks left.

On a real cluster every node needs coachlab importable (the same version): install it on the
nodes, or pass ``runtime_env={"pip": ["coachlab[ray]==<version>"]}``. Ray is imported lazily, so
importing this module costs nothing when Ray is not installed.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from coachlab.teaching.agents import Curves
from coachlab.teaching.experiments.blocks import Block, run_block
from coachlab.teaching.experiments.executors import ExperimentCancelled, Job
from coachlab.teaching.experiments.spec import ExperimentSpec


def _ray_block(spec: ExperimentSpec, block: Block) -> tuple[Block, Curves]:
    """The Ray task: one block, run where Ray put it."""
    return block, run_block(spec, block)


def ray_available() -> bool:
    """Whether Ray can be imported here."""
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


@dataclass
class RayExecutor:
    """An :class:`~coachlab.teaching.experiments.executors.Executor` on Ray.

    Attributes:
        address: Cluster address (``auto``, ``host:6379`` or ``ray://host:10001``); None starts
            a local Ray instance in this process (or reuses one already started).
        num_cpus: CPUs of a local instance (None = all); ignored when connecting to a cluster.
        shutdown: Shut Ray down after the run if this executor started it.
        runtime_env: Passed to ``ray.init`` (e.g. to install coachlab on the nodes).
        poll_s: How often to poll for finished tasks and the stop token [s].
    """

    address: str | None = None
    num_cpus: int | None = None
    shutdown: bool = True
    runtime_env: dict[str, Any] | None = None
    poll_s: float = 0.25
    _ray: Any = field(default=None, init=False, repr=False)

    def _connect(self) -> bool:
        """Initialise Ray if needed; returns whether this call started it.

        Raises:
            RuntimeError: If Ray is not installed.
        """
        try:
            import ray
        except ImportError as exc:
            raise RuntimeError("the ray executor needs Ray: pip install 'coachlab[ray]'") from exc
        self._ray = ray
        if ray.is_initialized():
            return False
        kwargs: dict[str, Any] = {
            "include_dashboard": False,
            "log_to_driver": False,
            "configure_logging": False,
        }
        if self.runtime_env is not None:
            kwargs["runtime_env"] = self.runtime_env
        if self.address:
            ray.init(address=self.address, **kwargs)
        else:
            ray.init(num_cpus=self.num_cpus, **kwargs)
        return True

    def run(self, job: Job) -> None:
        """Run every block of the job as a Ray task (see ``Executor``).

        Raises:
            ExperimentCancelled: When ``job.stop`` was set before every block was done.
            RuntimeError: If Ray is not installed.
        """
        started = self._connect()
        ray = self._ray
        try:
            task = ray.remote(_ray_block)
            pending: dict[Any, Block] = {task.remote(job.spec, b): b for b in job.todo}
            job.submitted()
            while pending:
                if job.stop.is_set():
                    for ref in pending:
                        ray.cancel(ref, force=True)
                    raise ExperimentCancelled(f"{len(pending)} block(s) not run")
                ready, _ = ray.wait(list(pending), num_returns=1, timeout=self.poll_s)
                for ref in ready:
                    block, curves = ray.get(ref)
                    del pending[ref]
                    job.progress(block.n_rollouts(job.spec))
                    job.finish(block, curves)
        finally:
            if started and self.shutdown:
                ray.shutdown()
