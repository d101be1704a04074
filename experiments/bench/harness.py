"""The timing harness of the benchmarks: medians of repeats, interleaved rounds (ratios of
one round share the machine's load of that moment), racetrackgym as the reference, and the
JSON result file."""

from __future__ import annotations

import json
import platform
import re
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np


def median_time(fn: Callable[[], object], repeats: int) -> tuple[float, list[float]]:
    """Median wall time of ``fn()`` (which must block until its work is done)."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times), times


def reference_env(map_name: str, noise_prob: float):
    """racetrackgym's own simulator (its noise on when noise_prob > 0)."""
    from racetrackgym.argument_parser import RacetrackParser
    from racetrackgym.environment import Environment

    args = [map_name] + (["-n", "-np", str(noise_prob)] if noise_prob > 0 else [])
    return Environment(RacetrackParser().parse_args(args))


def reference_steps_per_second(map_name: str, noise_prob: float, seconds: float, max_steps: int) -> float:
    """racetrackgym stepped one state at a time with random actions; restarts when done."""
    env = reference_env(map_name, noise_prob)
    rng = np.random.default_rng(0)
    env.reset()
    steps, t, start = 0, 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        _, _, done = env.step(int(rng.integers(9)))
        steps, t = steps + 1, t + 1
        if done or t >= max_steps:
            env.reset()
            t = 0
    return steps / (time.perf_counter() - start)


def interleaved(fns: dict[str, Callable[[], float]], repeats: int) -> dict[str, list[float]]:
    """Each ``fn()`` returns the seconds of its work; the fns run in turn, ``repeats``
    rounds, so that the ratios of one round share the machine's load of that moment."""
    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            times[name].append(fn())
    return times


def median_ratio(times: dict[str, list[float]], top: str, bottom: str) -> float:
    """The median over rounds of top / bottom (per-round ratios, see ``interleaved``)."""
    return statistics.median(t / b for t, b in zip(times[top], times[bottom], strict=True))


_LAUNCH_NOTHING = {"parameter", "get-tuple-element", "tuple", "bitcast", "constant"}


def kernels_per_iteration(compiled) -> int:
    """The kernels one iteration of a compiled program's largest loop runs: the
    instructions of its while bodies in the optimised HLO, less those that launch nothing
    (parameters, tuples, bitcasts, constants); a nested loop or branch counts once. Unlike
    a time it does not drift with the machine's load, and on CPU each kernel has a fixed
    cost of about a microsecond, so it tracks the loop's overhead."""
    text = compiled.as_text()
    bodies = set(re.findall(r"\bbody=%([\w.\-]+)", text))
    counts = [0]
    for block in re.split(r"\n(?=\S)", text):
        name = re.match(r"%([\w.\-]+) ", block)
        if name and name.group(1) in bodies:
            ops = re.findall(r"^\s*(?:ROOT )?%[\w.\-]+ = (?:\(.*?\)|\S+) ([a-z][\w\-]*)\(", block, re.M)
            counts.append(sum(op not in _LAUNCH_NOTHING for op in ops))
    return max(counts)


def write_result(name: str, result: dict, out: Path) -> Path:
    """Print the scalar figures and write ``out/bench-NAME.json`` (atomically)."""
    result["machine"] = {
        "platform": platform.platform(),
        "devices": [str(d) for d in jax.devices()],
        "jax": jax.__version__,
    }
    for key, value in result.items():
        if not isinstance(value, list | dict):
            print(f"{key:>40}: {value:,.4g}" if isinstance(value, float) else f"{key:>40}: {value}")
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"bench-{name}.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=2))
    tmp.replace(path)
    print(f"wrote {path}")
    return path
