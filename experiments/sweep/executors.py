"""Where the runs of a grid execute, behind one interface: ``executor.map(run_job, jobs)``
returns the runs' summaries in job order, from this process, a local process pool or a Ray
cluster; every executor uses the same folders and skip / resume rules."""

from __future__ import annotations

import concurrent.futures
import contextlib
import multiprocessing
import multiprocessing.managers
import os
import signal
import socket
import sys
from pathlib import Path

import jax

from experiments.sweep.cores import usable_cores
from experiments.sweep.errors import SweepError
from experiments.sweep.presets import Job
from experiments.sweep.progress import LiveDisplay, PlainDisplay, QueueDisplay, forward_events


def check_ray_address(address: str) -> None:
    """A HOST:PORT address must answer before Ray is asked (Ray itself retries for minutes)."""
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise SweepError(f"--address {address!r}: expected HOST:PORT or 'auto'")
    try:
        socket.create_connection((host, int(port)), timeout=5).close()
    except OSError as err:
        raise SweepError(
            f"--address {address}: no Ray cluster answers there ({err.strerror or err})"
        ) from None


class RayExecutor:
    """Each run as a Ray task on the cluster at ``address`` ('auto': the one this machine
    belongs to); ``out`` must be a path every node sees."""

    def __init__(self, address: str | None):
        self.address = address or "auto"
        if self.address != "auto":
            check_ray_address(self.address)

    def map(self, run_job, jobs: list[Job], out: Path, final_eval: str) -> list[dict]:
        try:
            import ray
        except ImportError as err:
            raise SweepError("--executor ray needs Ray: pip install '.[ray]'") from err
        try:
            ray.init(address=self.address, log_to_driver=False)
        except (ConnectionError, RuntimeError, ValueError) as err:
            raise SweepError(f"--address {self.address}: cannot connect to a Ray cluster ({err})") from None
        task = ray.remote(num_cpus=1)(run_job)
        try:
            refs = [task.remote(job, out.resolve(), final_eval, f"{job.agent} @ {job.map}") for job in jobs]
            return ray.get(refs)
        except ray.exceptions.RayTaskError as err:
            if isinstance(err.cause, SweepError):
                raise SweepError(str(err.cause)) from None
            raise
        finally:
            ray.shutdown()


def _die_with_parent(parent: int) -> None:
    """Pool worker start-up: the kernel kills this worker when the sweep's process dies
    (even by SIGKILL), so that no worker writes into a folder a resumed sweep has locked."""
    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(1)


def _quiet_child(parent: int) -> None:
    """The events' manager: Ctrl-C is the sweep's to handle, and it dies with the sweep."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _die_with_parent(parent)


def default_jobs(n_runs: int) -> int:
    """Runs at once by default: one per usable CPU core on a CPU backend (a run keeps about
    one core busy; docs/measurements.md has the throughput of 2 on 2 cores), at most the
    number of runs; 1 on an accelerator, whose memory one process takes."""
    if jax.default_backend() != "cpu":
        return 1
    return max(1, min(usable_cores(), n_runs))


class LocalExecutor:
    """The runs in this process (``n_jobs`` 1) or in a pool of ``n_jobs`` processes; on a
    terminal a live bar per run (drawn by this process), off one plain lines."""

    def __init__(self, n_jobs: int, live: bool | None = None):
        self.n_jobs = n_jobs
        self.live = sys.stderr.isatty() if live is None else live

    def map(self, run_job, jobs: list[Job], out: Path, final_eval: str) -> list[dict]:
        labels = [f"[{k + 1}/{len(jobs)}] {job.agent} @ {job.map}" for k, job in enumerate(jobs)]
        n_jobs = min(self.n_jobs, len(jobs))
        with LiveDisplay() if self.live else contextlib.nullcontext(PlainDisplay()) as display:
            if n_jobs <= 1:
                return [
                    run_job(job, out, final_eval, label, display)
                    for job, label in zip(jobs, labels, strict=True)
                ]
            return self._pool(run_job, jobs, labels, out, final_eval, display, n_jobs)

    def _pool(self, run_job, jobs, labels, out, final_eval, display, n_jobs) -> list[dict]:
        context = multiprocessing.get_context("spawn")  # JAX holds threads: no fork
        with _forwarded(display, context) if self.live else contextlib.nullcontext() as worker_display:
            pool = concurrent.futures.ProcessPoolExecutor(
                max_workers=n_jobs, mp_context=context, initializer=_die_with_parent, initargs=(os.getpid(),)
            )
            futures = [  # a worker without a display prints its own plain lines
                pool.submit(run_job, job, out, final_eval, label, worker_display)
                for job, label in zip(jobs, labels, strict=True)
            ]
            try:
                rows = [f.result() for f in futures]
            except BaseException:  # an error or Ctrl-C: stop the other runs now (they resume later)
                workers = list(getattr(pool, "_processes", {}).values())
                pool.shutdown(wait=False, cancel_futures=True)
                for worker in workers:
                    worker.terminate()
                raise
            pool.shutdown()
            return rows


@contextlib.contextmanager
def _forwarded(display, context):
    """A display for pool workers whose events ``display`` shows in this process: their
    queue lives in a manager process (Ctrl-C is the sweep's; it dies with the sweep)."""
    manager = multiprocessing.managers.SyncManager(ctx=context)
    manager.start(_quiet_child, (os.getpid(),))
    queue = manager.Queue()
    forwarder = forward_events(queue, display)
    try:
        yield QueueDisplay(queue)
    finally:
        with contextlib.suppress(OSError, EOFError):  # the manager may be gone already
            queue.put(None)
        forwarder.join(timeout=5)
        manager.shutdown()
