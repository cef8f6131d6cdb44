"""Test beds as PettingZoo ``ParallelEnv`` s.

- :mod:`sb3_deco_envs.random_mdp`: the networked random MDP of Sec. 5.1, with exact evaluation.
- :mod:`sb3_deco_envs.spread`: MPE Cooperative Spread (``mpe2``) with private rewards, Sec. 5.2.
- :mod:`sb3_deco_envs.factored_mdp`: a networked MDP for many agents.
- :mod:`sb3_deco_envs.credit_bed`: a credit-assignment bed with Eq. 5's advantage in closed form.
- :mod:`sb3_deco_envs.cacc` and :mod:`sb3_deco_envs.sumo`: vehicle platoons and traffic signals.
"""
