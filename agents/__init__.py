"""RL agents and rule baselines for the driving environments.

* :class:`~ctt_rl.agents.extractor.SceneEncoder`: permutation-invariant SB3 features
  extractor for the Dict observation;
* :mod:`ctt_rl.agents.factory`: PPO / MaskablePPO / SAC / DQN set up for an action type;
* :mod:`ctt_rl.agents.prior`: mode policies whose logits start from the CTT's prior;
* :mod:`ctt_rl.agents.baselines`: CTT-greedy, random mode, constant speed, IDM ego.
"""
