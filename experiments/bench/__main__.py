"""Speed measurements against racetrackgym or the bare cost of the work, in one run.

``python -m experiments.bench env|dsmc|train|replay|esr [options] [--out DIR]`` prints the
figures and their ratios and writes them as JSON (``DIR/bench-NAME.json``). Times are
medians of interleaved rounds: the machines are shared and noisy. Not a test: nothing here
asserts a speed. Each measurement has its own options (``... NAME --help``).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from experiments.bench import env, esr, evaluation, harness, replay, train
from racetrack_jax import TrackError, load_track, shipped_maps

MEASUREMENTS = {"env": env, "dsmc": evaluation, "train": train, "replay": replay, "esr": esr}


def parse_args(argv):
    parser = argparse.ArgumentParser(
        prog="python -m experiments.bench", description=__doc__.split("\n\n")[0], allow_abbrev=False
    )
    names = parser.add_subparsers(dest="name", required=True, metavar="NAME")
    for name, module in MEASUREMENTS.items():
        sub = names.add_parser(
            name, help=module.__doc__.split("\n\n")[0].replace("\n", " "), allow_abbrev=False
        )
        sub.add_argument("--out", type=Path, default=Path("bench-results"), help="folder for the JSON result")
        sub.add_argument("--map", default="maze", help="racetrackgym map name")
        sub.add_argument("--noise", type=float, default=0.25, help="noise probability")
        sub.add_argument("--repeats", type=int, default=7, help="timed rounds; medians are reported")
        sub.add_argument("--seconds", type=float, default=5.0, help="time given to racetrackgym")
        module.add_arguments(sub)
    args = parser.parse_args(argv)
    for name, value in vars(args).items():
        if (
            isinstance(value, int | float)
            and not isinstance(value, bool)
            and name not in ("w",)
            and value <= 0
        ):
            parser.error(f"--{name.replace('_', '-')} must be positive")
        if isinstance(value, float) and not math.isfinite(value):
            parser.error(f"--{name.replace('_', '-')} must be finite, got {value}")
    if args.out.exists() and not args.out.is_dir():
        parser.error(f"--out {args.out} is a file, not a folder")
    if getattr(args, "w", 0) < 0:
        parser.error("--w must be non-negative")
    if not 0.0 <= args.noise <= 1.0:
        parser.error("--noise must lie in [0, 1]")
    if args.map not in shipped_maps():  # the references (racetrackgym) load maps by name
        try:
            load_track(args.map)
            parser.error(f"--map {args.map}: the benchmarks take a racetrackgym map name, not a file")
        except TrackError as err:
            parser.error(f"--map: {err}")
    if args.name == "esr" and (args.episodes % 100 or args.w % 100 or args.u % 100):
        parser.error("--episodes, --w and --u must be multiples of 100 (L = 100)")
    if args.name == "replay" and not 10 <= args.log_capacity <= 26:
        parser.error("--log-capacity must lie in [10, 26] (the buffer must hold a 512 batch)")
    return args


def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    try:
        result = MEASUREMENTS[args.name].run(args)
    except ValueError as err:  # a setting the library refuses (its one validation layer): the arguments'
        print(f"python -m experiments.bench: error: {err}", file=sys.stderr)
        return 2
    harness.write_result(args.name, result, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
