"""Helpers of the sweep tests: the command in a process of its own or in this one, and the
results table's rows. (Imported by name: pytest puts tests/ on sys.path.)"""

import contextlib
import csv
import io
import os
import subprocess
import sys
import types
from pathlib import Path

from experiments.sweep.__main__ import main as sweep_command

TINY = Path(__file__).parent / "data" / "tiny.toml"
ROOT = Path(__file__).resolve().parents[1]


def sweep_process(*args, timeout=600):
    """The command in a process of its own (``--jobs 1`` unless given): returncode, stdout,
    stderr."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        [sys.executable, "-m", "experiments.sweep", *args, *([] if "--jobs" in args else ["--jobs", "1"])],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )


def sweep_main(*args, command=sweep_command):
    """The command in this process: returncode, stdout, stderr. Only what needs a process
    of its own (a kill, Ctrl-C, Ray, another device count) runs ``sweep_process``; the rest shares
    this worker's compiled programs (a subprocess pays 5-20 s to import and load them)."""
    err, out = io.StringIO(), io.StringIO()
    if command is sweep_command and "--jobs" not in args:
        args = (*args, "--jobs", "1")
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        try:
            code = command(list(args))
        except SystemExit as exit_:  # argparse's usage errors
            code = exit_.code
    return types.SimpleNamespace(returncode=code, stdout=out.getvalue(), stderr=err.getvalue())


def csv_rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))
