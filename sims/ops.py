"""Elementwise primitives of the task algebra: one source for numpy batches and compiled rows.

Every task writes its dynamics, step cost, failure test, observation and expert once, as
functions of a coefficient record and *columns* ``s[0], s[1], ...``: under numpy a column is an
``(n_rows,)`` array (``states.T``), under numba (:mod:`coachlab.teaching.fastkernel`) it is one
float of one row, and the very same function is compiled. Those functions use only arithmetic,
comparisons, ``np.sin``/``np.cos``/``np.sqrt``/``np.abs``/``np.mod``/``np.floor`` and the helpers
below - no ``if`` on values and no in-place writes.

Bit-identity: numpy's float64 ``exp``, ``arctan2`` and ``arccos`` use its own SIMD code on
AVX-512 machines, which differs from the C library in the last bit for a few percent of inputs;
numba calls the C library. The helpers here call the C library (through Python's ``math``) so the
numpy path and the compiled path compute the same bits (``sin``, ``cos``, ``sqrt``, ``hypot`` and
``mod`` already agree; ``tests/sims/test_ops.py`` checks all of them).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

_EXP = np.frompyfunc(math.exp, 1, 1)
_ATAN2 = np.frompyfunc(math.atan2, 2, 1)
_ACOS = np.frompyfunc(math.acos, 1, 1)


def _floats(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.astype(np.float64)
    return float(value)


def exp(x: Any) -> Any:
    """e**x, elementwise, with the C library's rounding."""
    return _floats(_EXP(x))


def arctan2(y: Any, x: Any) -> Any:
    """atan2(y, x) [rad], elementwise, with the C library's rounding."""
    return _floats(_ATAN2(y, x))


def arccos(x: Any) -> Any:
    """acos(x) [rad] for x in [-1, 1], elementwise, with the C library's rounding."""
    return _floats(_ACOS(x))


def where(condition: Any, a: Any, b: Any) -> Any:
    """``a`` where ``condition`` holds, else ``b`` (a branch-free select)."""
    return np.where(condition, a, b)


def clip(x: Any, low: Any, high: Any) -> Any:
    """``x`` limited to ``[low, high]``."""
    return np.minimum(np.maximum(x, low), high)


def wrap_period(x: Any, period: Any) -> Any:
    """``x`` wrapped to (-period / 2, period / 2] (``period`` > 0, in the unit of ``x``)."""
    half = 0.5 * period
    return half - np.mod(half - x, period)


def wrap(theta: Any) -> Any:
    """Angles [rad] wrapped to (-pi, pi] (:func:`wrap_period` of 2 pi; 0.5 * 2 pi is pi exactly)."""
    return wrap_period(theta, 2.0 * np.pi)


#: The helpers a compiled kernel must provide (fastkernel registers numba versions of them).
HELPERS = (exp, arctan2, arccos, where, clip, wrap_period, wrap)
