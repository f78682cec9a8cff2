"""Counterbalancing of condition orders: balanced Latin squares (Williams designs), random, fixed.

A study with ``n`` conditions gives participant ``k`` (0-based, in the order they were added) one
row of an order table. For ``balanced`` counterbalancing the table is a Williams design
(Williams 1949, "Experimental designs balanced for the estimation of residual effects of
treatments"): every block of ``n`` consecutive rows is a Latin square, so each condition appears
exactly once in each position per block; with an even ``n`` the ``n`` rows are also balanced for
first-order carry-over (each condition immediately follows every other condition exactly once).
An odd ``n`` has no such single square, so the table has ``2 n`` rows: the square followed by the
same rows reversed, which balances carry-over over the two blocks. Pure functions; randomness only
through a passed-in generator.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

Counterbalance = Literal["balanced", "random", "fixed"]
"""How condition orders are assigned: balanced Latin square, a random permutation, or as listed."""

COUNTERBALANCE: tuple[Counterbalance, ...] = ("balanced", "random", "fixed")


def williams_first_row(n: int) -> list[int]:
    """The first row ``0, 1, n-1, 2, n-2, ...`` of a Williams design of ``n`` conditions.

    Raises:
        ValueError: If ``n < 1``.
    """
    if n < 1:
        raise ValueError(f"need at least one condition, got {n}")
    row = [0]
    low, high = 1, n - 1
    take_low = True
    while len(row) < n:
        if take_low:
            row.append(low)
            low += 1
        else:
            row.append(high)
            high -= 1
        take_low = not take_low
    return row


def balanced_latin_square(n: int) -> list[list[int]]:
    """The order table of a Williams design (see the module docstring).

    Args:
        n: Number of conditions (>= 1).

    Returns:
        ``n`` rows for an even ``n`` (or ``n == 1``), ``2 n`` rows for an odd ``n > 1``; each row
        is a permutation of ``range(n)`` (condition indices in presentation order).

    Raises:
        ValueError: If ``n < 1``.
    """
    first = williams_first_row(n)
    square = [[(c + i) % n for c in first] for i in range(n)]
    if n % 2 == 1 and n > 1:
        square += [row[::-1] for row in square]
    return square


def block_size(n: int) -> int:
    """Participants per complete counterbalancing block (``n`` even, ``2 n`` odd, 1 for n = 1)."""
    return len(balanced_latin_square(n))


def condition_order(
    i_participant: int,
    n_conditions: int,
    scheme: Counterbalance,
    *,
    rng: np.random.Generator | None = None,
) -> list[int]:
    """The presentation order of participant ``i_participant``.

    Args:
        i_participant: The participant's 0-based index within the study.
        n_conditions: Number of conditions.
        scheme: ``balanced`` (row ``i mod block`` of :func:`balanced_latin_square`), ``random``
            (a permutation drawn from ``rng``) or ``fixed`` (the listed order).
        rng: Required for ``random``; seed it per participant so the draw is reproducible.

    Returns:
        Condition indices in the order the participant meets them.

    Raises:
        ValueError: For a negative index, an unknown scheme or ``random`` without ``rng``.
    """
    if i_participant < 0:
        raise ValueError(f"participant index must be >= 0, got {i_participant}")
    if scheme == "balanced":
        table = balanced_latin_square(n_conditions)
        return list(table[i_participant % len(table)])
    if scheme == "random":
        if rng is None:
            raise ValueError("random counterbalancing needs an rng")
        return [int(i) for i in rng.permutation(n_conditions)]
    if scheme == "fixed":
        if n_conditions < 1:
            raise ValueError(f"need at least one condition, got {n_conditions}")
        return list(range(n_conditions))
    raise ValueError(f"counterbalance must be one of {', '.join(COUNTERBALANCE)}, got {scheme!r}")


def participant_seed(study_seed: int, i_participant: int, salt: int = 0) -> int:
    """A reproducible 31-bit seed for a participant (and ``salt``, e.g. a condition index)."""
    seq = np.random.SeedSequence([study_seed & 0xFFFFFFFF, i_participant, salt])
    return int(seq.generate_state(1)[0] % (2**31))
