"""The CPU this process runs on: the cores it may use (the one count behind the sweep's
default ``--jobs`` and the test suite's workers, ``tests/conftest.py``), its load, its model
name and its widest vector instruction set (both recorded with each run). No JAX here, so
that reading it costs nothing at start-up."""

from __future__ import annotations

import os
import platform
from pathlib import Path


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity, as ``taskset`` sets it), not
    the machine's."""
    affinity = getattr(os, "sched_getaffinity", None)
    return len(affinity(0)) if affinity is not None else (os.cpu_count() or 1)


def load_average() -> float:
    """Processes running or waiting for a core, averaged over the last minute (the OS's
    load average); 0.0 where the OS keeps none."""
    try:
        return os.getloadavg()[0]
    except (AttributeError, OSError):
        return 0.0


CPUINFO = Path("/proc/cpuinfo")


def cpuinfo_field(key: str, cpuinfo: Path = CPUINFO) -> str | None:
    """The value of the first ``key : value`` line of Linux's ``cpuinfo``; None where there
    is none or the file cannot be read (another OS)."""
    try:
        for line in cpuinfo.read_text().splitlines():
            if line.startswith(key):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def cpu_model() -> str:
    """The CPU's model name (``cpuinfo``), else the machine type."""
    return cpuinfo_field("model name") or platform.machine()


# widest first: XLA's CPU code uses the widest the CPU has (capped by XLA_FLAGS'
# --xla_cpu_max_isa), and its float results depend on it (docs/reproduction.md, "Same config, same numbers?")
VECTOR_ISAS = ("avx512f", "avx2", "avx", "sse4_2")


def cpu_vector_isa(cpuinfo: Path = CPUINFO) -> str:
    """The widest of ``VECTOR_ISAS`` that the CPU's flags (``cpuinfo``) list, "" where none
    is or they cannot be read (another OS, another architecture)."""
    flags = set((cpuinfo_field("flags", cpuinfo) or "").split())
    return next((isa for isa in VECTOR_ISAS if isa in flags), "")
