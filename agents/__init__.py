"""RL agents and rule baselines (``ctt_rl.agents``)."""
