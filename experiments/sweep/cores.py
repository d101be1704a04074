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


def cpu_model() -> str:
    """The CPU's model name (Linux's /proc/cpuinfo), else the machine type."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.machine()


# widest first: XLA's CPU code uses the widest the CPU has (capped by XLA_FLAGS'
# --xla_cpu_max_isa), and its float results depend on it (docs/reproduction.md, "Same config, same numbers?")
VECTOR_ISAS = ("avx512f", "avx2", "avx", "sse4_2")


def cpu_vector_isa(cpuinfo: Path = Path("/proc/cpuinfo")) -> str:
    """The widest of ``VECTOR_ISAS`` that the CPU's flags (Linux's ``cpuinfo``) list, ""
    where none is or they cannot be read (another OS, another architecture)."""
    try:
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
                return next((isa for isa in VECTOR_ISAS if isa in flags), "")
    except OSError:
        pass
    return ""
