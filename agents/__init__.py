"""Pure-JAX TD3 (Fujimoto et al. 2018) with the protocol of Fan et al. (arXiv
2003.03419): networks, a pytree replay buffer, the agent and checkpointing."""

from agents.td3 import TD3, TD3Config, TD3Params, TD3State, make_td3, seed_keys

__all__ = ["TD3", "TD3Config", "TD3Params", "TD3State", "make_td3", "seed_keys"]
