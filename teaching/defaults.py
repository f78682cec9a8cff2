"""Per-task learning defaults shared by the headless runner and the live teaching session."""

from __future__ import annotations

#: Policy-search exploration std sigma0 per task [action units] (DESIGN.md "Calibration":
#: 30 N on cart-pole - 1-3 N learns nothing in 300 rollouts; 2 V on the pendulum; the wedge and
#: arm values are ours: 1/6 of the wedge's +-12 V range, 0.3 rad per arm joint).
PS_SIGMA0: dict[str, float] = {"cartpole": 30.0, "pendulum": 2.0, "wedge": 2.0, "arm": 0.3}
