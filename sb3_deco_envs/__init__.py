"""The paper's two test beds as PettingZoo ``ParallelEnv`` s.

- :mod:`sb3_deco_envs.random_mdp`: the networked random MDP of Sec. 5.1, with exact evaluation.
- :mod:`sb3_deco_envs.spread`: MPE Cooperative Spread (``mpe2``) with private rewards, Sec. 5.2.
"""
