"""Learners: DQN, DQNPR (prioritized replay), PPO and RND novelty, as pure functions of
explicit per-seed state, and the seed-vmapped loop that drives them (``agents.loop``).
A whole run, plain or with DSMC stages, is ``dsmc.esr.train``."""
