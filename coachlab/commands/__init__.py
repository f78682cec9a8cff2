"""Sub-commands of the coachlab CLI, one module each, and what several of them record."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path


def load_average() -> str:
    """The 1-minute load average, two decimals (the machine may be shared: times are bounds)."""
    return f"{os.getloadavg()[0]:.2f}"


def niceness() -> int:
    """This process's nice value (0: normal priority; heavy jobs here run at 19)."""
    return os.nice(0)


def commit() -> str:
    """The short commit of the checkout this package runs from, or "unknown"."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
            cwd=Path(__file__).parent,
        )
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return out.stdout.strip()
