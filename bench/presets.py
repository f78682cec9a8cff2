"""Reduced preset curves: a fingerprint of every paper-figure preset, to compare two versions.

Each preset of ``coachlab experiment`` is run with 2 runs and a few rollouts (20 for the
cart-pole, 30 elsewhere; Sequential hands over after 10 unless the preset says otherwise), in one
block per agent, with the kernel ``COACHLAB_KERNEL`` selects.
``bench/data/presets_before_refactor.npz`` was written by this script with the code before the
task-algebra refactor (commit 46ab516, default kernel); ``--compare`` reports, per preset, how
many curves are bit-identical and the largest difference in ulps.

``python -m coachlab.bench.presets OUT.npz [--compare REF.npz]``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

ROLLOUTS = {"cartpole": 20, "pendulum": 30, "wedge": 30, "arm": 30}
BEFORE = Path(__file__).parent / "data" / "presets_before_refactor.npz"


def _presets() -> dict[str, dict[str, Any]]:
    from coachlab.teaching.experiments.presets import PRESETS

    return PRESETS


def fingerprint() -> dict[str, np.ndarray]:
    """Every preset's reduced curves (and teacher cost), keyed ``preset/block/column``."""
    from coachlab.teaching.experiments.blocks import blocks, run_block
    from coachlab.teaching.experiments.spec import ExperimentSpec
    from coachlab.teaching.teachers import teacher_cost

    out: dict[str, np.ndarray] = {}
    for name, base in _presets().items():
        start = time.perf_counter()
        kw = dict(base, runs=2, block_runs=2, rollouts=ROLLOUTS[base["task"]])
        kw.setdefault("coach_episodes", 10)
        spec = ExperimentSpec(**kw)
        for block in blocks(spec):
            curves = run_block(spec, block)
            key = f"{name}/{block.name}"
            out[key + "/cost"] = curves.cost
            out[key + "/policy_cost"] = curves.policy_cost
            out[key + "/n_feedback"] = curves.n_feedback
        if "teacher" in spec.agents:
            out[f"{name}/teacher"] = np.array([teacher_cost(spec.task, spec.teacher)])
        print(f"{name}: {time.perf_counter() - start:.1f} s", flush=True)
    return out


def compare(new: dict[str, np.ndarray], ref: dict[str, np.ndarray]) -> None:
    """Print per preset: identical arrays, largest |difference| and largest ulp distance."""
    for preset in sorted({k.split("/")[0] for k in ref}):
        keys = [k for k in ref if k.startswith(preset + "/")]
        same = sum(np.array_equal(new[k], ref[k], equal_nan=True) for k in keys)
        worst_abs, worst_ulp = 0.0, 0.0
        for k in keys:
            a, b = np.asarray(new[k], float).ravel(), np.asarray(ref[k], float).ravel()
            ok = ~(np.isnan(a) & np.isnan(b))
            diff = np.abs(a[ok] - b[ok])
            if diff.size:
                scale = np.spacing(np.maximum(np.abs(a[ok]), np.abs(b[ok])))
                worst_abs = max(worst_abs, float(diff.max()))
                worst_ulp = max(worst_ulp, float((diff / scale).max()))
        print(
            f"  {preset}: {same}/{len(keys)} arrays bit-identical; "
            f"max |diff| {worst_abs:.3g}, max {worst_ulp:.3g} ulp"
        )


def main() -> None:
    """Write a fingerprint and optionally compare it with a stored one."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--compare", type=Path, nargs="?", const=BEFORE, default=None)
    args = parser.parse_args()
    new = fingerprint()
    np.savez(args.out, **new)
    if args.compare is not None:
        print(f"vs {args.compare}:")
        with np.load(args.compare) as ref:
            compare(new, dict(ref))


if __name__ == "__main__":
    main()
