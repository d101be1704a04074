"""The one divergence policy of a run: a seed whose learner went non-finite (network
parameters, mean loss or max |Q| in a call's diagnostics) stops the run or is marked, per
``RunConfig.on_divergence``."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from dsmc.esr.driver import Call


class DivergenceError(RuntimeError):
    """A seed's learner went non-finite; the message names the seed, call and values."""

    def __init__(self, seed: int, index: int, call: Call, what: str):
        self.seed, self.index, self.call, self.what = seed, index, call, what
        super().__init__(f"seed {seed} diverged in call {index} (episodes {call.start}-{call.end}): {what}")


def diverged(records: dict) -> dict[int, str]:
    """{seed: what went non-finite} from a call's diagnostics (empty when all are finite)."""
    if "params_finite" not in records:
        return {}
    out = {}
    for seed, ok in enumerate(np.asarray(records["params_finite"])):
        loss, q = float(records["loss"][seed]), float(records["q_abs_max"][seed])
        what = [name for name, bad in (("network parameters", not ok), ("loss", not math.isfinite(loss)),
                                       ("max |Q|", not math.isfinite(q))) if bad]  # fmt: skip
        if what:
            out[seed] = f"non-finite {', '.join(what)} (mean loss {loss:.3g}, max |Q| {q:.3g})"
    return out


def watch_divergence(
    records: dict, index: int, call: Call, action: str, marked: dict[int, int], first_seed: int = 0
) -> list[str]:
    """The one divergence policy: a seed whose learner went non-finite in call ``index``
    raises DivergenceError (``action`` "stop") or is marked with its first such call in
    ``marked`` ("mark"; it trains on and is left out of the best snapshot). ``marked`` is
    keyed by the seed's place in the batch; the errors and descriptions name its id
    (``first_seed`` + place, as the run's files do). Returns the descriptions of the newly
    marked seeds."""
    news = []
    for seed, what in diverged(records).items():
        if action == "stop":
            raise DivergenceError(first_seed + seed, index, call, what)
        if seed not in marked:
            marked[seed] = index
            news.append(str(DivergenceError(first_seed + seed, index, call, what)))
    return news
