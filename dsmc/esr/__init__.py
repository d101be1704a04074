"""DSMC evaluation stages with restart (thesis chapters 4-5) on top of ``agents``: the
stage rules and evaluation engine (``stages``), pseudo initial states (``pseudo``), the
run's configuration (``config``), the ESR state and its stage hooks (``hooks``), the run
driver with ``train`` (``driver``) and its divergence policy (``divergence``)."""

from dsmc.esr.config import RunConfig, records_memory, replay_memory
from dsmc.esr.divergence import DivergenceError, diverged, watch_divergence
from dsmc.esr.driver import (
    Call,
    CallResult,
    Checkpoint,
    Run,
    RunState,
    seed_policy,
    start_grp_curves,
    stored_policy,
    train,
)
from dsmc.esr.stages import StageConfig

__all__ = [
    "Call",
    "CallResult",
    "Checkpoint",
    "DivergenceError",
    "Run",
    "RunConfig",
    "RunState",
    "StageConfig",
    "diverged",
    "records_memory",
    "replay_memory",
    "seed_policy",
    "start_grp_curves",
    "stored_policy",
    "train",
    "watch_divergence",
]
