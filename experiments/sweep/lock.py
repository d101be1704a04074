"""The lock that keeps one sweep at a time on a results folder (``OUT/.sweep.lock``)."""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

from experiments.sweep.errors import SweepError


class FolderLock:
    """An exclusive lock on a results folder: a second sweep on it fails at once instead of
    racing on sweep.json and repeating work."""

    def __init__(self, out: Path):
        self.path = out / ".sweep.lock"

    def __enter__(self):
        self.file = open(self.path, "a+")
        try:
            fcntl.flock(self.file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self.file.seek(0)
            holder = self.file.read().strip() or "another process"
            self.file.close()
            raise SweepError(
                f"another sweep ({holder}) is running on {self.path.parent}; wait for it or use another --out"
            ) from None
        self.file.seek(0)
        self.file.truncate()
        self.file.write(f"pid {os.getpid()}")
        self.file.flush()
        return self

    def __exit__(self, *exc):
        fcntl.flock(self.file, fcntl.LOCK_UN)
        self.file.close()
