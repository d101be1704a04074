"""Progress of a run: a live bar per run on a terminal (rich), plain lines off one, and
always the run's log.

A run reports through its ``Progress``, which writes the log and hands each event to a
display: ``PlainDisplay`` prints lines (off a terminal: nohup, a pipe, CI), ``LiveDisplay``
draws one rich bar per run, ``QueueDisplay`` sends the events of a pool worker to the
sweep's process, whose ``forward_events`` thread draws them, so that several runs share one
terminal without garbling it.
"""

from __future__ import annotations

import collections
import dataclasses
import re
import sys
import threading
import time
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, TextColumn
from rich.progress import Progress as RichProgress
from rich.table import Column


@dataclasses.dataclass(frozen=True)
class CallStats:
    """What one training call reports: the useful share of its seed-steps; E(J_O) and psi,
    seed means at its last block (None before the first stage); the pseudo frontier at its
    last U-stage, each of min / 10th percentile / median goal distance the least over seeds
    (how near any seed's pseudo states have come; the curves keep each seed's; None where it
    ran none); the mean loss and the largest |Q|."""

    useful: float
    e_orig: float | None
    psi: float | None
    frontier: tuple[float, float, float] | None
    loss: float
    q_abs_max: float

    def stage_text(self) -> str:
        """E(J_O) and psi ('' before the first stage)."""
        return "" if self.e_orig is None else f"E(J_O) {self.e_orig:.3f} psi {self.psi:.2f}"

    @staticmethod
    def frontier_text(frontier: tuple[float, float, float]) -> str:
        return "frontier {:.0f}/{:.0f}/{:.0f} (least over seeds)".format(*frontier)  # not the curves' means

    def line(self) -> str:
        """The plain line's note (the log's format)."""
        note = f"useful {self.useful:.2f}"
        if self.e_orig is not None:
            note += f" {self.stage_text()}"
        if self.frontier is not None:
            note += f" pseudo {self.frontier_text(self.frontier)}"
        return note + f" loss {self.loss:.3g} max|Q| {self.q_abs_max:.3g}"


@dataclasses.dataclass(frozen=True)
class PhaseEvent:
    """A phase of a run began, or something happened to it (one line): of a run of
    ``total`` episodes, ``done`` of them when the event says (a run starting or resuming)."""

    label: str
    text: str
    total: int | None = None
    done: int | None = None


@dataclasses.dataclass(frozen=True)
class CallEvent:
    """A run finished a call: ``done`` of ``total`` episodes (``first`` when this process
    began), the estimated seconds left (NaN before a rate is known)."""

    label: str
    done: int
    first: int
    total: int
    eta_s: float
    stats: CallStats


def _eta(seconds: float) -> str:
    if seconds != seconds:  # NaN
        return "-:--:--"
    minutes, secs = divmod(int(seconds), 60)
    return f"{minutes // 60}:{minutes % 60:02d}:{secs:02d}"


class PlainDisplay:
    """One line per event on stderr: a call's line carries a timestamp."""

    def show(self, event: PhaseEvent | CallEvent) -> None:
        if isinstance(event, PhaseEvent):
            line = f"{event.label}: {event.text}"
        else:
            line = (
                f"{time.strftime('%H:%M:%S')} {event.label}: {event.done}/{event.total} episodes "
                f"{event.stats.line()} ETA {event.eta_s:.0f}s"
            )
        print(line, file=sys.stderr, flush=True)


class LiveDisplay:
    """A rich bar per run from its first event (episodes, ETA, E(J_O), psi, the last pseudo
    frontier, the phase or event, such as a marked seed or the result); no plain lines on
    the terminal (the log has them). A context manager: the bars live inside it."""

    def __init__(self, console: Console | None = None):
        fixed = lambda width: Column(no_wrap=True, min_width=width)  # episodes and the ETA are never cut
        self.bars = RichProgress(
            TextColumn("{task.description}", table_column=Column(no_wrap=True, overflow="ellipsis")),
            BarColumn(bar_width=16),
            MofNCompleteColumn(table_column=fixed(13)),
            TextColumn("ETA {task.fields[eta]}", table_column=fixed(12)),
            TextColumn("{task.fields[stats]}", table_column=Column(no_wrap=True, overflow="ellipsis")),
            console=console or Console(file=sys.stderr),
            refresh_per_second=2,
        )
        self.tasks: dict[str, int] = {}
        self.frontier: dict[str, tuple[float, float, float]] = {}

    def __enter__(self) -> LiveDisplay:
        self.bars.start()
        return self

    def __exit__(self, *exc) -> None:
        self.bars.stop()

    def _task(self, label: str, total: int | None = None, done: int = 0) -> int:
        if label not in self.tasks:
            self.tasks[label] = self.bars.add_task(label, total=total, completed=done, eta="", stats="")
        return self.tasks[label]

    def show(self, event: PhaseEvent | CallEvent) -> None:
        if isinstance(event, PhaseEvent):
            task = self._task(event.label, event.total)
            fields = {"stats": event.text} | ({} if event.done is None else {"completed": event.done})
            self.bars.update(task, **fields)
            return
        stats = event.stats
        if stats.frontier is not None:
            self.frontier[event.label] = stats.frontier
        shown = [stats.stage_text()] if stats.e_orig is not None else []
        if event.label in self.frontier:
            shown.append(CallStats.frontier_text(self.frontier[event.label]))
        task = self._task(event.label, event.total, event.first)
        self.bars.update(
            task, total=event.total, completed=event.done, eta=_eta(event.eta_s), stats="  ".join(shown)
        )


class QueueDisplay:
    """A pool worker's display: its events go to the sweep's process (``forward_events``)."""

    def __init__(self, queue):
        self.queue = queue

    def show(self, event: PhaseEvent | CallEvent) -> None:
        self.queue.put(event)


def forward_events(queue, display) -> threading.Thread:
    """Start a thread that shows the events of ``queue`` on ``display`` until it gets None."""

    def drain():
        try:
            while (event := queue.get()) is not None:
                display.show(event)
        except (OSError, EOFError):  # the manager stopped (Ctrl-C): the sweep is ending
            return

    thread = threading.Thread(target=drain, daemon=True)
    thread.start()
    return thread


class Progress:
    """A run's progress: every event into its log, and onto ``display`` (plain lines when
    none is given)."""

    RATE_CALLS = (
        5  # the ETA's rate is the last calls': later episodes are longer, a process's first call compiles
    )

    def __init__(self, log: Path, label: str, total: int, display=None):
        self.log, self.label, self.total = log, label, total
        self.display = display or PlainDisplay()
        self.start = time.perf_counter()
        self.marks: collections.deque = collections.deque(maxlen=self.RATE_CALLS + 1)  # (time, episodes done)

    def _write(self, line: str) -> None:
        with open(self.log, "a") as f:
            f.write(f"{time.strftime('%H:%M:%S')} {line}\n")

    def log_line(self, line: str, done: int | None = None) -> None:
        """A phase or event (``done``: the episodes done, where the phase says, as training
        begins): into the log, and onto the display."""
        self._write(f"{self.label}: {line}")
        self.display.show(PhaseEvent(self.label, line, self.total, done))

    def update(self, done: int, first_done: int, stats: CallStats) -> None:
        """A call finished: ``done`` episodes of the run (``first_done`` when this process
        began). The ETA is the rate of the last ``RATE_CALLS`` calls of this process (of its
        first call alone, compilation included, until there is a second)."""
        now = time.perf_counter()
        self.marks.append((now, done))
        since, from_done = self.marks[0] if len(self.marks) > 1 else (self.start, first_done)
        rate = (done - from_done) / (now - since) if now > since and done > from_done else 0.0
        eta = (self.total - done) / rate if rate else float("nan")
        self._write(f"{self.label}: {done}/{self.total} episodes {stats.line()} ETA {eta:.0f}s")
        self.display.show(CallEvent(self.label, done, first_done, self.total, eta, stats))


@dataclasses.dataclass(frozen=True)
class LoggedTime:
    """Seconds a run's log shows it took: ``train_s``, each call from the line before it
    within one process (the first call of a process from its ``training`` line, so its
    compilation counts, as it does in any run); ``evaluation_s``, the final evaluation from
    its first line to ``done``."""

    train_s: float
    evaluation_s: float


_CALL_LINE = re.compile(r"\d+/\d+ episodes ")


def logged_time(text: str) -> LoggedTime | None:
    """``Progress``'s lines read back: the run's measured seconds, or None when the log does
    not hold a finished run (no call, or no ``done`` after a final evaluation). Only the
    time of day is written, so a gap is taken modulo a day; the time between processes (a
    stopped run, resumed later) is not counted."""
    train = evaluation = 0.0
    last, phase = None, None
    for line in text.splitlines():
        stamp, _, rest = line.partition(" ")
        try:
            hours, minutes, seconds = (int(x) for x in stamp.split(":"))
        except ValueError:
            continue  # not a progress line
        now, message = hours * 3600 + minutes * 60 + seconds, rest.partition(": ")[2]
        if message.startswith("training"):
            last, phase = now, "train"
        elif message.startswith("final evaluation ("):
            last, phase = now, "evaluation"
        elif phase == "train" and _CALL_LINE.match(message):
            train, last = train + (now - last) % 86400, now
        elif phase == "evaluation" and message.startswith("done:"):
            evaluation, phase = float((now - last) % 86400), None
    return LoggedTime(train, evaluation) if train > 0 and phase is None and last is not None else None
