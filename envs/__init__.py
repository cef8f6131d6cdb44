"""The paper's two test beds as PettingZoo ``ParallelEnv`` s.

- :mod:`envs.random_mdp`: the networked random MDP of Sec. 5.1, with exact evaluation.
- :mod:`envs.spread`: MPE Cooperative Spread (``mpe2``) with private rewards, Sec. 5.2.
"""
