"""Key maps: which keys a task understands and what correction h (or actuation) each one means.

In teach mode a key gives a correction h in {-1, 0, +1} per action dimension ("the action should
have been larger / smaller"); in tele-operation the keys held down drive the actuator at full
strength (hold = full actuation, nothing held = zero). Maps per task (DESIGN.md):

- cart-pole and wedge: left / right give h = -1 / +1 on the single action;
- pendulum: the effector-space rule right -> sign(cos theta), up -> sign(sin theta), left and down
  negate, so the teacher thinks "push the weight right / up" (``coachlab.sims.pendulum.key_to_h``);
- arm (several joints): up / down (or the digit keys) select a joint, left / right give the sign
  of the correction on the selected joint.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from coachlab.sims.base import FloatArray, Task

LEFT, RIGHT, UP, DOWN = "ArrowLeft", "ArrowRight", "ArrowUp", "ArrowDown"


@dataclass(frozen=True)
class KeyBinding:
    """One key a map understands.

    Attributes:
        key: Browser key name (``KeyboardEvent.key``).
        label: What it does, for the page's help and on-screen buttons.
    """

    key: str
    label: str


class KeyMap:
    """Base key map over ``n_action`` action dimensions; subclasses say what keys mean."""

    name = "base"

    def __init__(self, n_action: int, bindings: tuple[KeyBinding, ...]) -> None:
        self.n_action = n_action
        self.bindings = bindings

    @property
    def keys(self) -> tuple[str, ...]:
        """The key names this map understands."""
        return tuple(b.key for b in self.bindings)

    def select(self, key: str, selection: int) -> int | None:
        """The new selection if ``key`` is a selection key, else None."""
        return None

    def correction(self, key: str, state: FloatArray, selection: int) -> FloatArray:
        """Correction h ``(n_action,)`` in {-1, 0, +1} for ``key`` in ``state`` ``(n_state,)``."""
        raise NotImplementedError

    def teleop_action(
        self,
        held: tuple[str, ...],
        state: FloatArray,
        selection: int,
        low: FloatArray,
        high: FloatArray,
    ) -> FloatArray:
        """Actuator command ``(n_action,)`` for the keys held: full actuation along their h.

        Dimensions no held key drives get zero (clipped into the bounds).
        """
        total = np.zeros(self.n_action)
        for key in held:
            if self.select(key, selection) is None:
                total += self.correction(key, state, selection)
        direction = np.sign(total)
        neutral = np.clip(0.0, low, high)
        return np.where(direction > 0, high, np.where(direction < 0, low, neutral))


class AxisKeyMap(KeyMap):
    """Left / right give h = -1 / +1 on one action dimension (cart-pole force, wedge motor)."""

    name = "axis"

    def __init__(self, n_action: int = 1, dim: int = 0, what: str = "action") -> None:
        super().__init__(
            n_action,
            (
                KeyBinding(LEFT, f"{what}: more negative"),
                KeyBinding(RIGHT, f"{what}: more positive"),
            ),
        )
        self.dim = dim

    def correction(self, key: str, state: FloatArray, selection: int) -> FloatArray:
        """-1 for left, +1 for right on ``dim``."""
        h = np.zeros(self.n_action)
        h[self.dim] = -1.0 if key == LEFT else 1.0 if key == RIGHT else 0.0
        return h


class EffectorKeyMap(KeyMap):
    """Arrows in effector space through a state-dependent rule ``rule(key, state) -> h``."""

    name = "effector"

    def __init__(self, rule: Callable[[str, FloatArray], FloatArray], n_action: int = 1) -> None:
        super().__init__(
            n_action,
            (
                KeyBinding(LEFT, "push the weight left"),
                KeyBinding(RIGHT, "push the weight right"),
                KeyBinding(UP, "push the weight up"),
                KeyBinding(DOWN, "push the weight down"),
            ),
        )
        self.rule = rule

    def correction(self, key: str, state: FloatArray, selection: int) -> FloatArray:
        """Correction h from the rule, broadcast to ``(n_action,)``."""
        return np.broadcast_to(np.asarray(self.rule(key, state), float), (self.n_action,)).copy()


class JointKeyMap(KeyMap):
    """Up / down (or 1 ... n) select a joint; left / right give -1 / +1 on the selected joint."""

    name = "joint"

    def __init__(self, n_action: int) -> None:
        digits = tuple(KeyBinding(str(i + 1), f"select joint {i + 1}") for i in range(n_action))
        super().__init__(
            n_action,
            (
                KeyBinding(LEFT, "selected joint: decrease"),
                KeyBinding(RIGHT, "selected joint: increase"),
                KeyBinding(UP, "select the previous joint"),
                KeyBinding(DOWN, "select the next joint"),
                *digits[:9],
            ),
        )

    def select(self, key: str, selection: int) -> int | None:
        """Up / down cycle through the joints; digits pick one."""
        if key == UP:
            return (selection - 1) % self.n_action
        if key == DOWN:
            return (selection + 1) % self.n_action
        if key.isdigit() and 1 <= int(key) <= self.n_action:
            return int(key) - 1
        return None

    def correction(self, key: str, state: FloatArray, selection: int) -> FloatArray:
        """-1 / +1 on the selected joint for left / right."""
        h = np.zeros(self.n_action)
        h[selection] = -1.0 if key == LEFT else 1.0 if key == RIGHT else 0.0
        return h


def _pendulum_rule(key: str, state: FloatArray) -> FloatArray:
    """DESIGN.md's effector rule on theta = state[0] (used if the task module has no own rule)."""
    theta = float(state[0])
    if key in (LEFT, RIGHT):
        h = np.sign(np.cos(theta))
    else:
        h = np.sign(np.sin(theta))
    return np.asarray(-h if key in (LEFT, DOWN) else h, float)


def keymap_for(task: Task) -> KeyMap:
    """The key map of a task.

    Its own ``keymap()`` if it has one (task plugins), else by its spec name; other tasks get a
    generic map from their action dimensions (one action: left / right; several: select a
    dimension, then left / right).
    """
    own = getattr(task, "keymap", None)
    if callable(own):
        custom: KeyMap = own()
        return custom
    spec = task.spec
    if spec.name == "cartpole":
        return AxisKeyMap(spec.n_action, what="force on the cart (+ is right)")
    if spec.name == "wedge":
        return AxisKeyMap(spec.n_action, what="wheel torque")
    if spec.name == "pendulum":
        module = importlib.import_module(type(task).__module__)
        rule: Callable[[str, FloatArray], FloatArray] = getattr(module, "key_to_h", _pendulum_rule)
        return EffectorKeyMap(rule, spec.n_action)
    if spec.n_action == 1:
        return AxisKeyMap(1)
    return JointKeyMap(spec.n_action)
