"""Learners: DQN, DQNPR (prioritized replay), PPO and RND novelty, as pure functions of
explicit per-seed state, driven in seed-vmapped, block-compiled loops by ``dsmc.training``.

``agents.train(config, key)`` runs a whole ``dsmc.esr.RunConfig`` (plain or staged)."""


def __getattr__(name):
    if name == "train":  # lazily: dsmc.esr imports the learners from this package
        from dsmc.esr import train

        return train
    raise AttributeError(f"module 'agents' has no attribute {name!r}")
