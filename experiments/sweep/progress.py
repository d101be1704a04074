"""Progress of a run: a live line on a terminal, plain lines off one, always the run's log."""

from __future__ import annotations

import sys
import time
from pathlib import Path


class Progress:
    """A live line per run on a terminal; off a terminal (nohup, a pipe) one plain line per
    finished call and per phase; always the run's log."""

    def __init__(self, log: Path, label: str, total: int):
        self.log, self.label, self.total = log, label, total
        self.tty = sys.stderr.isatty()
        self.start = time.perf_counter()

    def log_line(self, line: str) -> None:
        """A phase or event: into the log, and onto the terminal on its own line."""
        with open(self.log, "a") as f:
            f.write(f"{time.strftime('%H:%M:%S')} {self.label}: {line}\n")
        clear = "\r\033[K" if self.tty else ""
        print(f"{clear}{self.label}: {line}", file=sys.stderr, flush=True)

    def update(self, done: int, first_done: int, note: str) -> None:
        elapsed = time.perf_counter() - self.start
        rate = (done - first_done) / elapsed if elapsed > 0 and done > first_done else 0.0
        eta = (self.total - done) / rate if rate else float("nan")
        line = f"{self.label}: {done}/{self.total} episodes {note} ETA {eta:.0f}s"
        with open(self.log, "a") as f:
            f.write(f"{time.strftime('%H:%M:%S')} {line}\n")
        if self.tty:
            print(f"\r\033[K{line}", end="" if done < self.total else "\n", file=sys.stderr, flush=True)
        else:
            print(f"{time.strftime('%H:%M:%S')} {line}", file=sys.stderr, flush=True)
