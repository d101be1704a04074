"""The CPU cores this process may use: the one count behind the sweep's default ``--jobs``
and the test suite's workers (``tests/conftest.py``). No JAX here, so that reading it costs
nothing at start-up."""

from __future__ import annotations

import os


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity, as ``taskset`` sets it), not
    the machine's."""
    affinity = getattr(os, "sched_getaffinity", None)
    return len(affinity(0)) if affinity is not None else (os.cpu_count() or 1)
