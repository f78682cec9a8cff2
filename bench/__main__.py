"""Run every benchmark: ``python -m coachlab.bench`` (``make bench``)."""

from __future__ import annotations

import importlib


def main() -> None:
    """Run each benchmark module's ``main()`` that exists in this build."""
    for name in ("headless", "live"):
        try:
            module = importlib.import_module(f"coachlab.bench.{name}")
        except ModuleNotFoundError:
            continue
        print(f"== bench/{name}.py")
        module.main()


if __name__ == "__main__":
    main()
