"""The sweep's progress: a live bar per run on a terminal, events from pool workers drawn by
the sweep's process, plain lines off a terminal."""

import io
import multiprocessing

from rich.console import Console

from experiments.sweep.executors import _forwarded
from experiments.sweep.progress import CallEvent, CallStats, LiveDisplay, PhaseEvent, PlainDisplay, Progress

LABEL = "[1/2] EIDP-G crash single @ hansen-bigger"
STAGED = CallStats(1.0, 0.125, 0.25, (68.0, 85.0, 126.0), 2.6, 58.0)
UNSTAGED = CallStats(0.98, 0.25, 0.5, None, 2.5, 57.0)  # a call without a U-stage


class Recorder:
    def __init__(self):
        self.events = []

    def show(self, event):
        self.events.append(event)


def _table(display: LiveDisplay, width: int) -> str:
    console = Console(file=io.StringIO(), width=width, force_terminal=True, record=True)
    console.print(display.bars.make_tasks_table(display.bars.tasks))
    return console.export_text()


def test_the_live_bar_shows_episodes_eta_e_orig_and_the_last_frontier():
    display = LiveDisplay(Console(file=io.StringIO(), width=140, force_terminal=True))
    display.show(CallEvent(LABEL, 41_000, 40_000, 100_000, 3332.0, STAGED))
    display.show(CallEvent("[2/2] DQN @ hansen-bigger", 15_000, 14_000, 100_000, float("nan"), UNSTAGED))
    display.show(CallEvent(LABEL, 42_000, 40_000, 100_000, 3300.0, UNSTAGED))
    lines = _table(display, 140).splitlines()
    eidp = next(line for line in lines if line.startswith(LABEL))
    # the later call had no U-stage: the bar keeps the frontier of the last one
    assert "42000/100000" in eidp and "ETA 0:55:00" in eidp
    assert "E(J_O) 0.250 psi 0.50" in eidp and "frontier 68/85/126 (least over seeds)" in eidp
    dqn = next(line for line in lines if line.startswith("[2/2] DQN"))
    assert "15000/100000" in dqn and "ETA -:--:--" in dqn
    # at 80 columns the label and the statistics give way, the episodes and the ETA do not
    narrow = _table(display, 80)
    assert "42000/100000 ETA 0:55:00" in narrow and "15000/100000 ETA -:--:--" in narrow


def test_a_phase_becomes_the_runs_state_with_no_line_on_the_terminal(tmp_path):
    out = io.StringIO()
    display = LiveDisplay(Console(file=out, width=140, force_terminal=True))
    progress = Progress(tmp_path / "log", LABEL, 100_000, display)
    with display:
        progress.update(1000, 0, STAGED)
        progress.log_line("final evaluation: snapshot 11 of 100")
    assert f"{LABEL}: final evaluation" not in out.getvalue()  # the bar says it, no line above it
    assert "final evaluation: snapshot 11 of 100" in _table(display, 140)
    log = (tmp_path / "log").read_text().splitlines()  # the log keeps the plain lines
    assert log[0].endswith(f"{LABEL}: 1000/100000 episodes {STAGED.line()} ETA {log[0].split()[-1]}")
    assert log[1].endswith(f"{LABEL}: final evaluation: snapshot 11 of 100")


def test_every_run_has_its_bar_from_the_start_of_its_training(tmp_path):
    display = LiveDisplay(Console(file=io.StringIO(), width=140, force_terminal=True))
    first = Progress(tmp_path / "a", LABEL, 100_000, display)
    second = Progress(tmp_path / "b", "[2/2] DQN @ maze", 100_000, display)
    first.log_line("training", done=0)
    second.log_line("training from episode 40000", done=40_000)  # resumed: no call finished yet
    table = _table(display, 140)
    assert "0/100000" in table and "40000/100000" in table and "training from episode 40000" in table


def test_the_eta_follows_the_recent_calls_not_the_compilation(tmp_path, monkeypatch):
    from experiments.sweep import progress as module

    clock = iter([0.0, 100.0, 110.0, 120.0])  # the first call compiles (100 s), then 10 s a call
    monkeypatch.setattr(module.time, "perf_counter", lambda: next(clock))
    recorder = Recorder()
    progress = Progress(tmp_path / "log", LABEL, 10_000, recorder)
    for done in (1000, 2000, 3000):
        progress.update(done, 0, UNSTAGED)
    etas = [event.eta_s for event in recorder.events]
    assert etas[0] == 900.0  # one call known: its rate, compilation included
    assert etas[1:] == [80.0, 70.0]  # then the calls since: 1,000 episodes in 10 s


def test_plain_lines_off_a_terminal(capsys):
    PlainDisplay().show(CallEvent(LABEL, 41_000, 40_000, 100_000, 3332.4, STAGED))
    PlainDisplay().show(PhaseEvent(LABEL, "training"))
    first, second = capsys.readouterr().err.splitlines()
    assert first.endswith(
        f"{LABEL}: 41000/100000 episodes useful 1.00 E(J_O) 0.125 psi 0.25 pseudo frontier 68/85/126 "
        "(least over seeds) loss 2.6 max|Q| 58 ETA 3332s"
    )
    assert second == f"{LABEL}: training"


def test_pool_workers_events_reach_the_sweeps_display():
    context = multiprocessing.get_context("spawn")
    recorder = Recorder()
    events = [PhaseEvent(LABEL, "training"), CallEvent(LABEL, 1000, 0, 100_000, 60.0, STAGED)]
    with _forwarded(recorder, context) as worker_display:
        workers = [context.Process(target=worker_display.show, args=(event,)) for event in events]
        for worker in workers:  # one after another: the order is the workers'
            worker.start()
            worker.join()
    assert recorder.events == events  # every event, whole, after the context ends
