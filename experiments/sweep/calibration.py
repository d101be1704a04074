"""The dry run's estimate from runs kept in the repository: what a finished run of the same
agent type (or, failing that, of the same kind: map, noise, learner, method, network widths) took on
the machine that ran it, read from its log, and scaled to this machine by a short fixed
benchmark timed here and on that machine (``results/calibration.json``). Runs that no
committed run calibrates are probed (``experiments.sweep.budget``)."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from agents.networks import MLP
from dsmc.esr.config import LEARNER_KINDS
from experiments.sweep.cores import cpu_model
from experiments.sweep.errors import SweepError
from experiments.sweep.files import config_changes
from experiments.sweep.folder import SweepFolder
from experiments.sweep.presets import Job, job_record

RESULTS = Path(__file__).resolve().parents[2] / "results"  # the runs kept in the repository
REFERENCE = RESULTS / "calibration.json"  # the benchmark's seconds on the machine that ran them


@dataclasses.dataclass(frozen=True)
class Estimate:
    """Seconds one run takes here: ``likely`` (with a range ``low``-``high``) and what the
    figure rests on (``basis``)."""

    low: float
    likely: float
    high: float
    basis: str


def run_kind(map_name, noise, learner, method, hidden, engine) -> tuple:
    """The key that a committed run and a job must share for one to calibrate the other:
    one place for its fields and their order, read from a run's record or a job's config."""
    return (map_name, float(noise), learner, method, tuple(hidden), engine)


@dataclasses.dataclass(frozen=True)
class Measured:
    """A finished run's measured cost: its config record (``config.json``), row, the seconds
    its log shows (training, final evaluation), and its ``kind``: map, noise, learner,
    method, the network's widths and the final evaluation's engine. The widths belong to the
    kind: a network of 256-unit layers took about 4 times the time per episode of the
    64-unit one on hansen-bigger (docs/esr-plus.md)."""

    config: dict
    row: dict
    train_s: float
    evaluation_s: float
    kind: tuple

    @classmethod
    def read(cls, config: dict, row: dict, train_s: float, evaluation_s: float) -> Measured:
        """Raises KeyError where the record lacks a field of the kind."""
        hidden = config[LEARNER_KINDS[row["learner"]].section]["hidden"]
        kind = run_kind(row["map"], row["noise"], row["learner"], row["method"], hidden, row["final_eval"])
        return cls(config, row, train_s, evaluation_s, kind)

    def seconds_for(self, cfg) -> float:
        """Its seconds scaled to ``cfg``: training by episodes x seeds, the final evaluation by
        snapshots x seeds (the two grow with those; a run of a kind does the same work per
        episode)."""
        own = self.config
        snapshots = lambda episodes, every: math.ceil(episodes / every)
        train = self.train_s * (cfg.episodes * cfg.seeds) / (own["episodes"] * own["seeds"])
        evaluation = (
            self.evaluation_s
            * (snapshots(cfg.episodes, cfg.snapshot_every) * cfg.seeds)
            / (snapshots(own["episodes"], own["snapshot_every"]) * own["seeds"])
        )
        return train + evaluation


def committed_folders(root: Path = RESULTS) -> list[Path]:
    """The results folders under ``root`` (each holds a ``sweep.json``)."""
    return [grid.parent for grid in sorted(root.rglob("sweep.json"))]


def committed_runs(root: Path = RESULTS) -> list[Measured]:
    """Every finished run of ``committed_folders(root)`` whose log shows its time; runs whose
    files are unreadable are left out."""
    runs = []
    for folder in committed_folders(root):
        sweep = SweepFolder(folder)
        for slug in sweep.finished():
            run = sweep.run(slug)
            try:
                summary, config, time_ = run.summary(), run.stored_config(), run.logged_time()
                if time_ is not None and config is not None:
                    runs.append(Measured.read(config, summary["row"], time_.train_s, time_.evaluation_s))
            except (SweepError, KeyError, TypeError, ValueError):
                continue  # an older or damaged run calibrates nothing
    return runs


def benchmark_seconds(repeats: int = 5) -> float:
    """Seconds of a fixed piece of the loop's work, the median of ``repeats`` compiled calls:
    200 Adam steps of the thesis's Q-network (15-64-64-9) on batches of 512, as DQN's update
    makes every 4 environment steps. It tells this machine's speed for this work from the
    reference machine's (``REFERENCE``) in about a second."""
    net, opt = MLP(out=9), optax.adam(8e-4)
    x = jax.random.normal(jax.random.key(0), (512, 15))
    params = net.init(jax.random.key(1), x)

    @jax.jit
    def steps(params):
        def step(carry, _):
            params, state = carry
            grads = jax.grad(lambda p: jnp.mean(nn.relu(net.apply(p, x)) ** 2))(params)
            updates, state = opt.update(grads, state)
            return (optax.apply_updates(params, updates), state), None

        return jax.lax.scan(step, (params, opt.init(params)), None, length=200)[0][0]

    jax.block_until_ready(steps(params))  # compiles
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        jax.block_until_ready(steps(params))
        times.append(time.perf_counter() - started)
    return float(np.median(times))


def write_reference(path: Path = REFERENCE, processes: int = 7) -> dict:
    """Time the benchmark in ``processes`` fresh processes here and record their median as
    the reference: run it on the machine that ran the committed runs, with nothing else
    running. One process's figure is steady, but processes differ (0.13 to 0.22 s on
    the 2-core VM of the committed runs: docs/measurements.md), hence several."""
    code = "from experiments.sweep.calibration import benchmark_seconds; print(benchmark_seconds(21))"
    seconds = [
        float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)
        for _ in range(processes)
    ]
    record = {
        "benchmark_s": float(np.median(seconds)),
        "per_process_s": [round(x, 4) for x in seconds],
        "machine": f"{cpu_model()}, {os.cpu_count()} cores, {jax.devices()[0].device_kind}",
        "note": "experiments.sweep.calibration.benchmark_seconds on the machine of the committed runs, other "
        "processes stopped; the runs themselves ran two at once on its 2 cores",
    }
    path.write_text(json.dumps(record, indent=2) + "\n")
    return record


@dataclasses.dataclass(frozen=True)
class Calibration:
    """The committed runs and this machine's speed against theirs (``speed``: how many times
    as long the benchmark takes here)."""

    runs: list[Measured]
    speed: float

    @classmethod
    def here(cls, root: Path = RESULTS) -> Calibration | None:
        """None where nothing is committed to calibrate with (no runs, or no reference)."""
        runs = committed_runs(root)
        try:
            reference = json.loads((root / REFERENCE.name).read_text())["benchmark_s"]
        except (OSError, ValueError, KeyError, TypeError):
            return None
        return cls(runs, benchmark_seconds() / float(reference)) if runs else None

    def estimate(self, job: Job, engine: str) -> Estimate | None:
        """The job's seconds here from the committed runs of its agent type (the same config
        record: ``config_changes``), else of its kind (``Measured.kind``; the range is theirs);
        None where none matches."""
        cfg, wanted = job.config, job_record(job)
        kind = run_kind(cfg.map, cfg.noise, cfg.learner, cfg.stage.method, cfg.learner_config.hidden, engine)
        same_kind = [m for m in self.runs if m.kind == kind]
        scaled = ("track_sha1", "episodes", "seeds", "snapshot_every")  # seconds_for scales these
        same_type = [m for m in same_kind if not config_changes(m.config, wanted, ignore=scaled)]
        for runs, basis, spread in (
            (same_type, "committed run", 0.25),
            (same_kind, "committed runs of kind", 0.5),
        ):
            if runs:
                seconds = [self.speed * m.seconds_for(cfg) for m in runs]
                likely = float(np.mean(seconds))
                low, high = min(min(seconds), likely * (1 - spread)), max(max(seconds), likely * (1 + spread))
                return Estimate(low, likely, high, basis)
        return None


if __name__ == "__main__":  # python -m experiments.sweep.calibration: record this machine as the reference
    print(json.dumps(write_reference(), indent=2))
