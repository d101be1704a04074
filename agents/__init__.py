"""Learners: DQN, DQNPR (prioritized replay), PPO and RND novelty, as pure functions of
explicit per-seed state, driven in seed-vmapped, block-compiled loops by ``dsmc.training``."""
