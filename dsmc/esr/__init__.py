"""DSMC evaluation stages with restart (thesis chapters 4-5) on top of ``agents``: the
stage rules and evaluation engine (``stages``), pseudo initial states (``pseudo``) and a
whole run with its driver (``run``)."""

from dsmc.esr.run import CallResult, DivergenceError, Run, RunConfig, RunState, diverged, replay_memory, train
from dsmc.esr.stages import StageConfig

__all__ = [
    "CallResult",
    "DivergenceError",
    "Run",
    "RunConfig",
    "RunState",
    "StageConfig",
    "diverged",
    "replay_memory",
    "train",
]
