import os
import shutil
import tempfile
import types
from pathlib import Path

import pytest

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
# One persistent compilation cache for the session, shared by the sweep subprocesses (they
# inherit the environment): the suite compiles the same programs many times, and a warm
# cache turns a 17 s tiny run into 4 s (measured). Set here, before any test imports jax.
_COMPILATION_CACHE = None
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _COMPILATION_CACHE = tempfile.mkdtemp(prefix="dsmc-esr-jax-cache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _COMPILATION_CACHE
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "-1")


@pytest.hookimpl(optionalhook=True)  # without xdist (-p no:xdist) there is no such hook
def pytest_xdist_auto_num_workers(config):
    """``-n auto``: one worker per core this process may use (its CPU affinity, as ``taskset``
    sets it); xdist itself asks psutil, which counts the machine's cores."""
    if os.environ.get("PYTEST_XDIST_AUTO_NUM_WORKERS"):
        return None  # xdist's own variable decides
    from experiments.sweep.cores import usable_cores  # the sweep's own count (no JAX import)

    return usable_cores()


def pytest_collection_modifyitems(config, items):
    """The slow tests first (a stable sort: each keeps its place among its kind). xdist hands
    each worker a contiguous share and steals from a busy worker's tail, never its last two:
    with the long tests up front the workers end on short ones, not one idle while the
    other finishes a minute-long test (longest first, the classic rule for balancing)."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


def pytest_sessionfinish(session, exitstatus):
    if _COMPILATION_CACHE is not None:
        shutil.rmtree(_COMPILATION_CACHE, ignore_errors=True)


@pytest.fixture(scope="session")
def finished_tiny_run(tmp_path_factory):
    """A finished tiny DQN run (tests/data/tiny.toml at 200 episodes: 2 seeds, 2 snapshots),
    shared by the tests that read one: its job, folder and summary. Copy it to change it."""
    from experiments.sweep.presets import build_jobs, load_preset
    from experiments.sweep.runner import run_job

    out = tmp_path_factory.mktemp("finished")
    job = build_jobs(load_preset(str(Path(__file__).parent / "data" / "tiny.toml")), episodes=200)[0]
    summary = run_job(job, out)
    return types.SimpleNamespace(job=job, folder=out / job.slug, summary=summary)
