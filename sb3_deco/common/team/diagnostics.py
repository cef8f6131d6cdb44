"""How well a Deco team's reward estimates know what each agent's own action does to the team reward.

The truncated counterfactual advantage (paper, Eq. 5) rests on ``E[r̄ | s, a^i] − E[r̄ | s]``, the effect of agent
``i``'s own action on the team reward. An estimator can explain most of ``r̄``'s variance (the hour's load, the
traffic's demand, which no action changes) and still know nothing of that effect; its R² against ``r̄``
(``team/estimator_r2``, :meth:`~sb3_deco.common.team.team.DecoTeam.estimator_r2`) does not tell the two apart.
:func:`own_direction_r2` measures the effect itself on a fresh env, by one-step counterfactuals: it needs an env
that ``copy.deepcopy`` copies in its simulation state (the copy steps on exactly as the env would; an env that
pickles through ``EzPickle`` is rebuilt from its constructor's arguments instead, unless it defines
``__deepcopy__``), and a reward that the step's state and joint action decide. :class:`OwnDirectionCallback`
logs it during training.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import torch as th

from sb3_deco.common.team.acting import act, fresh_joint_env
from sb3_deco.common.team.callback import TeamCallback
from sb3_deco.common.team.callbacks import _due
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
    _check_probes(n_steps, every, n_draws)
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


class OwnDirectionCallback(TeamCallback):
    """
    Measure :func:`own_direction_r2` every ``eval_freq`` joint steps and log it: ``deco/own_direction_r2`` (the
    median over the agents) and ``deco/own_direction_r2_min`` to the team's logger (TensorBoard, CSV), and each
    measurement in :attr:`timesteps` and :attr:`scores`.

    The probes draw from the policies' random streams, which are put back afterwards, so training goes on as it
    would have without the callback. Each measurement costs about ``n_steps`` joint steps plus
    ``N · n_draws · n_steps / every`` copied steps of the env (each copy a ``copy.deepcopy``).

    :param eval_freq: joint env steps between measurements
    :param env: a zero-argument factory of the env to probe (None: the team's own); a team that trains on a
        transformed reward (e.g. scaled by a wrapper) needs an env that gives the same reward
    :param n_steps: see :func:`own_direction_r2`
    :param every: see :func:`own_direction_r2`
    :param n_draws: see :func:`own_direction_r2`
    :param seed: reset seed of the probed env, the same at every measurement
    :param verbose: 1 prints each measurement
    """

    def __init__(
        self,
        eval_freq: int,
        env: Callable[[], Any] | None = None,
        n_steps: int = 720,
        every: int = 7,
        n_draws: int = 6,
        seed: int | None = 0,
        verbose: int = 0,
    ):
        super().__init__(verbose)
        if int(eval_freq) < 1:
            raise ValueError(f"eval_freq must be a positive number of joint steps, got {eval_freq!r}")
        _check_probes(n_steps, every, n_draws)
        self.eval_freq, self.env, self.seed = int(eval_freq), env, seed
        self.n_steps, self.every, self.n_draws = n_steps, every, n_draws
        #: joint steps of each measurement
        self.timesteps: list[int] = []
        #: agent -> score, one dict per measurement
        self.scores: list[dict[str, float]] = []
        self._last = 0

    def _on_training_start(self) -> None:
        if not self.team.algo_class.uses_reward_estimator:
            raise ValueError(f"{self.team.algo_class.__name__} has no reward estimator to measure")
        self._last = self.num_timesteps

    def measure(self) -> dict[str, float]:
        """
        Measure now and log.

        :return: agent -> the score
        """
        team = self.team
        with _streams_kept(team):
            scores = own_direction_r2(team, self.env, self.n_steps, self.every, self.n_draws, self.seed)
        self.timesteps.append(team.num_timesteps)
        self.scores.append(scores)
        values = np.array([v for v in scores.values() if np.isfinite(v)])
        if len(values):
            team.logger.record("deco/own_direction_r2", float(np.median(values)))
            team.logger.record("deco/own_direction_r2_min", float(values.min()))
        if self.verbose >= 1:
            summary = f"median {np.median(values):.3f}, min {values.min():.3f}" if len(values) else "no variation"
            print(f"own-direction R² at {team.num_timesteps} joint steps: {summary}")
        self._last = team.num_timesteps
        return scores

    def _on_update(self) -> bool:
        if _due(self.num_timesteps, self._last, self.eval_freq):
            self.measure()
        return True


def _check_probes(n_steps: int, every: int, n_draws: int) -> None:
    """:raises ValueError: unless ``n_steps >= 1``, ``every >= 1`` and ``n_draws >= 2``"""
    if n_steps < 1 or every < 1 or n_draws < 2:
        raise ValueError(f"need n_steps >= 1, every >= 1 and n_draws >= 2, got {n_steps}, {every}, {n_draws}")


@contextmanager
def _streams_kept(team: Any) -> Iterator[None]:
    """Run the block, then put back the global torch and numpy generators and every learner's own streams."""
    outer = th.random.get_rng_state(), np.random.get_state()  # noqa: NPY002
    own = {a: copy.deepcopy(m._rng_streams) for a, m in team.models.items()}
    try:
        yield
    finally:
        th.random.set_rng_state(outer[0])
        np.random.set_state(outer[1])  # noqa: NPY002
        for agent, streams in own.items():
            team.models[agent]._rng_streams = streams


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
