"""How well a Deco team's reward estimates know what each agent's own action does to the team reward.

The truncated counterfactual advantage (paper, Eq. 5) rests on ``E[r̄ | s, a^i] − E[r̄ | s]``, the effect of agent
``i``'s own action on the team reward. An estimator can explain most of ``r̄``'s variance (the hour's load, the
traffic's demand, which no action changes) and still know nothing of that effect; its R² against ``r̄``
(``team/estimator_r2``, :meth:`~sb3_deco.common.team.team.DecoTeam.estimator_r2`) does not tell the two apart.
:func:`own_direction_r2` measures the effect itself on a fresh env, by one-step counterfactuals: it needs an env
that ``copy.deepcopy`` copies in its simulation state (the copy steps on exactly as the env would; an env that
pickles through ``EzPickle`` is rebuilt from its constructor's arguments instead, unless it defines
``__deepcopy__``), and a reward that the step's state and joint action decide.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

import numpy as np

from sb3_deco.common.team.acting import act, fresh_joint_env
from sb3_deco.common.vec_env.joint import JointVecEnv


def own_direction_r2(
    team: Any,
    env: Callable[[], Any] | None = None,
    n_steps: int = 720,
    every: int = 7,
    n_draws: int = 6,
    seed: int | None = None,
    deterministic: bool = False,
) -> dict[str, float]:
    """
    The share of the variance of each agent's own-action effect on ``r̄`` that its estimate explains.

    The team acts for ``n_steps`` joint steps on a fresh env (``env``'s, else its own factory's or the instance it
    trains on). At every ``every``-th step, for each learner ``i``, ``n_draws`` actions ``b_k ~ π^i`` are drawn at
    its observation, the other agents' actions kept as they were chosen; a copy of the env steps each joint action
    once and gives ``r̄_k``. With ``d_k = r̄_k − mean_k r̄_k`` (the effect of ``b_k``, against the policy's mean
    over the draws) and ``d̂_k`` the same of the agent's estimate ``R(s, (b_k, a^{-i}); λ^i)``, the score is
    ``1 − Σ (d̂_k − d_k)² / Σ d_k²`` over every state and draw: 1 when the estimate ranks and spaces the agent's
    own actions as the team reward does, 0 when it predicts no effect, below 0 when it predicts a wrong one.

    :param team: a :class:`~sb3_deco.common.team.team.DecoTeam` whose algorithm has a reward estimator
    :param env: a zero-argument factory of the PettingZoo ``ParallelEnv`` to probe (e.g. a held-out period's)
    :param n_steps: joint steps of the policies' trajectory
    :param every: steps between two probed states (a number prime to a daily or signal cycle probes all its phases)
    :param n_draws: actions drawn per agent and state (at least 2)
    :param seed: reset seed of the fresh env
    :param deterministic: the trajectory's actions are the policies' modes (the probes are always drawn)
    :return: agent -> the score (NaN where the team reward did not vary with the agent's action)
    :raises ValueError: without a reward estimator, for ``n_steps``, ``every`` < 1 or ``n_draws`` < 2, or when a
        copy of the env is not in the env's state
    """
    if not team.algo_class.uses_reward_estimator:
        raise ValueError(f"{team.algo_class.__name__} has no reward estimator")
    if n_steps < 1 or every < 1 or n_draws < 2:
        raise ValueError(f"need n_steps >= 1, every >= 1 and n_draws >= 2, got {n_steps}, {every}, {n_draws}")
    joint, obs, states = fresh_joint_env(team, seed, env)
    agents = list(team.env_agents)
    errors = {a: 0.0 for a in team.models}
    spread = {a: 0.0 for a in team.models}
    for t in range(n_steps):
        chosen = team._act(obs, deterministic)
        executed = [joint.executed_action(i, chosen[a]) for i, a in enumerate(agents)]
        if t % every == 0:
            for agent, model in team.models.items():
                i = agents.index(agent)
                rewards, joint_actions = [], []
                for _ in range(n_draws):
                    probe = list(executed)
                    probe[i] = joint.executed_action(i, act(team, {agent: obs[agent]}, False)[agent])
                    step = _copy_of(joint).step(probe)
                    rewards.append(float(step.team_rewards[0]))
                    joint_actions.append(step.joint_actions[0])
                truth = np.asarray(rewards) - np.mean(rewards)
                guess = model.predict_team_reward(np.repeat(states, n_draws, axis=0), np.stack(joint_actions))
                guess = guess - guess.mean()
                errors[agent] += float(np.sum((guess - truth) ** 2))
                spread[agent] += float(np.sum(truth**2))
        step = joint.step(executed)
        obs, states = step.obs, step.states
    joint.close()
    return {a: 1.0 - errors[a] / spread[a] if spread[a] > 0 else float("nan") for a in team.models}


def _copy_of(joint: JointVecEnv) -> JointVecEnv:
    """:return: a deep copy of ``joint``, checked to be in its env's state (its global state and observations)"""
    twin = copy.deepcopy(joint)
    env, other = joint.envs[0], twin.envs[0]
    same = list(other.agents) == list(env.agents)
    if same and joint.uses_env_state:
        same = np.array_equal(np.asarray(other.state()), np.asarray(env.state()))
    if not same:
        raise ValueError(
            f"a deep copy of {joint.env_name} is not in the env's state (agents or state() differ), so a one-step "
            "counterfactual on it says nothing; give the env a __deepcopy__ that copies its simulation state "
            "(EzPickle envs are rebuilt from their constructor's arguments)"
        )
    return twin
