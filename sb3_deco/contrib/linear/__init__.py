"""The paper's linear experiment (Sec. 5.1): all agents' linear learners stepped together as arrays.

:class:`~sb3_deco.contrib.linear.batched_team.BatchedLinearTeam` runs one online step of every agent at once on the
random networked MDP, equal to the per-agent SB3 path (tested); ``examples/linear_random_mdp.py`` uses it.
"""

from sb3_deco.contrib.linear.batched_team import BatchedLinearTeam

__all__ = ["BatchedLinearTeam"]
