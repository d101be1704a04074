"""The W / L / U schedule of a run's stages (thesis Algorithm 7, lines 19-31; Appendix
A.1), in one place: which episodes are stage points, how many stages a seed runs, where
the driver's calls must end, and the sizes of the logs that hold every stage's results.

Per seed, with e the episodes it has finished: W pre-training episodes with no stage; at
e = W the first stage point (the L-stage; with restarts the first U-stage, the selection);
then the L-stage at every e = W + bL <= episodes and the U-stage at every e = W + jU <
episodes (a selection at the last episode would train no one).
"""

from __future__ import annotations

import dataclasses

import jax


@dataclasses.dataclass(frozen=True)
class Schedule:
    """The stage points of one run: ``episodes`` per seed, ``W``, ``L`` (the block), ``U``;
    ``staged``: whether there are stages at all, ``restarts``: whether U-stages select
    pseudo initial states (EIDP / EPRP)."""

    episodes: int
    W: int
    L: int
    U: int
    staged: bool
    restarts: bool

    @property
    def n_blocks(self) -> int:
        """Rows of the per-block logs: e = bL for b = 0 .. episodes / L."""
        return self.episodes // self.L + 1

    @property
    def selections(self) -> list[int]:
        """The episodes of the U-stages, W + jU < episodes (none without restarts)."""
        return list(range(self.W, self.episodes, self.U)) if self.restarts else []

    @property
    def n_sets(self) -> int:
        """Rows of the selection log and sets the archive holds: one per U-stage and one
        spare (at least 1, so that the tables keep a shape without restarts)."""
        return len(self.selections) + 1

    def counts(self) -> tuple[int, int]:
        """(L-stages, U-stages) one seed runs; (0, 0) without stages."""
        if not self.staged or self.episodes < self.W:
            return 0, 0
        return (self.episodes - self.W) // self.L + 1, len(self.selections)

    def call_ends(self, snapshot_every: int) -> list[int]:
        """Where the driver's calls end: every snapshot boundary and the run's end, and in
        staged runs W and every selection after it (a call hands out the selections it
        holds)."""
        ends = set(range(snapshot_every, self.episodes + 1, snapshot_every)) | {self.episodes}
        if self.staged:
            ends.add(min(self.W, self.episodes))
            ends |= set(self.selections[1:])
        return sorted(e for e in ends if e > 0)

    def selections_in(self, start: int, end: int) -> list[int]:
        """The indices j of the U-stages in the call of episodes (start, end] (the selection
        at e = W = 0, before training, belongs to the first call)."""
        first = start if start == 0 else start + 1
        return [j for j, e in enumerate(self.selections) if first <= e <= end]

    def selection_index(self, episode: jax.Array) -> jax.Array:
        """j of the U-stage at ``episode`` (traced)."""
        return (episode - self.W) // self.U

    def is_l_stage(self, episode: jax.Array) -> jax.Array:
        """Whether a seed that has finished ``episode`` episodes (a block boundary) runs the
        L-stage (traced)."""
        return episode >= self.W

    def is_u_stage(self, episode: jax.Array) -> jax.Array:
        """Whether it runs the U-stage (traced; False without restarts)."""
        due = (episode >= self.W) & ((episode - self.W) % self.U == 0) & (episode < self.episodes)
        return due & self.restarts
