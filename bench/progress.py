"""Progress lines of a running benchmark section, on stderr (the report goes to JSON)."""

from __future__ import annotations

import sys
import time

_START = time.perf_counter()


def log(message: str) -> None:
    """Print ``message`` to stderr with the seconds since this module was imported."""
    print(f"[{time.perf_counter() - _START:7.1f} s] {message}", file=sys.stderr, flush=True)
