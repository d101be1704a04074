"""DSMC evaluation stages with restart (thesis chapters 4-5) on top of ``agents``: the
stage rules and evaluation engine (``stages``), pseudo initial states (``pseudo``), the
run's configuration (``config``), the ESR state and its stage hooks (``hooks``), the run
driver (``driver``), whole runs as functions (``whole_run``) and the divergence policy
(``divergence``)."""

from dsmc.esr.config import RunConfig, learner_memory, records_memory
from dsmc.esr.divergence import DivergenceError, diverged, watch_divergence
from dsmc.esr.driver import Call, CallResult, Checkpoint, Run, RunState
from dsmc.esr.stages import StageConfig
from dsmc.esr.whole_run import policy_template, seed_policy, start_grp_curves, stored_policy, train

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
    "learner_memory",
    "records_memory",
    "seed_policy",
    "start_grp_curves",
    "policy_template",
    "stored_policy",
    "train",
    "watch_divergence",
]
