"""``dsmc-esr COMMAND [ARGS]``: the project's command lines under one console script.

Each command is a module's ``main(argv)``, the same as ``python -m MODULE ARGS``; its
``--help`` lists its arguments. A dispatcher of its own (not argparse subparsers): each
command keeps its own parser, and only the named command's module is imported.
"""

from __future__ import annotations

import importlib
import sys

COMMANDS = {
    "sweep": ("experiments.sweep.__main__", "run a preset's grid of training runs, resumable"),
    "report": ("experiments.report", "figures and report.md of a results folder"),
    "bench": ("experiments.bench.__main__", "speed measurements against the reference"),
    "collect": ("experiments.sweep.collect", "gather finished runs into one results folder"),
    "selection-bias": (
        "experiments.selection_bias",
        "the thesis's best-of-estimates protocol against exact values",
    ),
    "crash-candidates": ("experiments.crash_candidates", "where the crash strategy's candidates fall"),
    "start-cells": ("experiments.start_cells", "each run's best snapshot start cell by start cell"),
    "goal-episodes": ("experiments.goal_episodes", "each seed's goal episodes from a run's call files"),
    "esr-diagnosis": ("experiments.esr_diagnosis", "what holds finished runs back, from their kept curves"),
    "snapshot-average": (
        "experiments.snapshot_average",
        "a finished run's snapshots scored with their parameters averaged over nearby ones",
    ),
    "ceilings": ("experiments.ceilings", "the return-optimal policy's GRP beside the maximum, per setting"),
    "policy-regret": (
        "experiments.policy_regret",
        "where a run's best policy loses against the return-optimal one, state by state",
    ),
    "ppo-diagnosis": (
        "experiments.ppo_diagnosis",
        "a PPO run's greedy against sampled policy, critic against bounds",
    ),
    "watch": ("experiments.watch", "load a finished run's best policy, play and draw its episodes"),
    "scaling": ("experiments.scaling", "the scaling learning experiment"),
}


def usage() -> str:
    width = max(map(len, COMMANDS))
    lines = ["usage: dsmc-esr COMMAND [ARGS]  (dsmc-esr COMMAND --help for its arguments)", "", "commands:"]
    return "\n".join(lines + [f"  {name:<{width}}  {what}" for name, (_, what) in COMMANDS.items()])


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"error: unknown command {name!r}\n{usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    return int(module.main(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
