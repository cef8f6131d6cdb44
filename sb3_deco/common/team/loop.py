"""``TeamLoop``: one team's training loop, the data flow of the paper's Alg. 1 and 2 batched over a rollout.

Collect (the joint env step, every agent's buffer), then the end of the rollout (local fits, consensus over the
graph, ``r̂`` and the advantages from the mixed parameters), then the update (one stacked update where the agents
are alike, else one ``train()`` per agent), then the callbacks (docs/algorithms.md has the steps). Each agent's SB3
hooks (``_setup_learn``, ``callback.on_step``, ``_update_info_buffer``, ``train``, ``dump_logs``) are called in
the order ``OnPolicyAlgorithm.learn`` calls them, so SB3 callbacks, loggers and ``save``/``load`` work on every
agent unchanged. The loop owns where the episodes are (the last observations and states, which copies start
afresh); the team owns the learners, the env and the graph.
"""

from __future__ import annotations

import time
from typing import Any, Protocol

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.type_aliases import MaybeCallback

from sb3_deco.common.agent.base_algorithm import DecoOnPolicyAlgorithm
from sb3_deco.common.agent.normalization import set_team_reward_scale
from sb3_deco.common.agent.stacked_update import StackedActors, acting_obstacle, stacking_obstacle, train_stacked
from sb3_deco.common.consensus.manager import RoundSchedule
from sb3_deco.common.param_checks import check_total_timesteps
from sb3_deco.common.team.acting import fixed_action
from sb3_deco.common.team.builder import JointEnv, check_memory
from sb3_deco.common.team.callback import TeamCallback, agent_callbacks
from sb3_deco.common.team.fits import finish_rollouts, local_updates
from sb3_deco.common.team.memory import release_heap
from sb3_deco.common.team.monitor import TeamMonitor
from sb3_deco.common.utils import joint_action_vector


class TeamParts(Protocol):
    """What the loop reads and calls of its team (:class:`~sb3_deco.common.team.team.DecoTeam`)."""

    algo_class: type[DecoOnPolicyAlgorithm]
    models: dict[str, DecoOnPolicyAlgorithm]
    joint_env: JointEnv
    env_agents: list[str]
    agents: list[str]
    fixed_policies: dict[str, Any]
    _env_index: dict[str, int]
    consensus: Any
    monitor: TeamMonitor
    logs_disagreement: bool
    n_envs: int
    seed: int | None
    verbose: int
    stack_agents: bool
    memory_limit: float | None

    @property
    def num_timesteps(self) -> int: ...  # pragma: no cover

    @property
    def reads_next_joint_action(self) -> bool: ...  # pragma: no cover

    def _model_env_indices(self) -> list[int]: ...  # pragma: no cover

    def _all_actions(self, own: dict[str, np.ndarray]) -> dict[str, np.ndarray]: ...  # pragma: no cover

    def _configure_logging(self, tb_log_name: str, reset_num_timesteps: bool) -> None: ...  # pragma: no cover


def draw(model: DecoOnPolicyAlgorithm, obs: np.ndarray) -> tuple[np.ndarray, th.Tensor]:
    """:return: ``model``'s sampled actions at ``obs`` and their log-probabilities, from its own streams"""
    with model.random_streams():
        return model.act(obs)


class TeamLoop:
    """
    :param team: the team it trains (its learners, joint env, graph, monitor and hooks)
    """

    def __init__(self, team: TeamParts):
        self.team = team
        self.obs: dict[str, np.ndarray] | None = None
        self.states: np.ndarray | None = None
        self.episode_starts = np.ones(team.n_envs, dtype=bool)
        #: Why the last update ran agent by agent (None: stacked, or not tried).
        self.stacking_obstacle: str | None = None

    # ------------------------------------------------------------------ the outer loop
    def learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback,
        log_interval: int | None,
        tb_log_name: str | None,
        reset_num_timesteps: bool,
        progress_bar: bool,
    ) -> None:
        """:meth:`DecoTeam.learn <sb3_deco.common.team.team.DecoTeam.learn>`: set up every agent as SB3's ``learn``
        does, then :meth:`run`."""
        total_timesteps = check_total_timesteps(total_timesteps)
        team = self.team
        tb_log_name = tb_log_name or team.algo_class.__name__
        models = list(team.models.values())
        rollout = models[0].n_steps * team.n_envs
        samples = -(-int(total_timesteps) // rollout) * rollout  # whole rollouts, each adding a replay sample per step
        check_memory(team.joint_env, models, samples, team.memory_limit)
        for model in models:
            model.reserve_replay(samples)
        team._configure_logging(tb_log_name, reset_num_timesteps)
        if reset_num_timesteps or self.obs is None:
            if self.obs is None:
                team.joint_env.seed(team.seed)
            self.restart_episodes()
        items: list[Any] = [] if callback is None else (list(callback) if isinstance(callback, list) else [callback])
        team_callbacks: list[TeamCallback] = [cb for cb in items if isinstance(cb, TeamCallback)]
        agent_items = [cb for cb in items if not isinstance(cb, TeamCallback)]
        callbacks = agent_callbacks(list(team.models), agent_items, progress_bar)
        total = total_timesteps
        for i, model in enumerate(models):
            # Every agent has the same step count, so each returns the same total.
            total, callbacks[i] = model._setup_learn(
                total_timesteps, callbacks[i], reset_num_timesteps, tb_log_name, False
            )
        for model, cb in zip(models, callbacks, strict=True):
            cb.on_training_start({"total_timesteps": total, "self": model, "team": team}, {})
        for team_cb in team_callbacks:
            team_cb.init_callback(team)
        self.run(total, callbacks, team_callbacks, log_interval)

    def run(
        self,
        total: int,
        callbacks: list[BaseCallback],
        team_callbacks: list[TeamCallback],
        log_interval: int | None,
    ) -> None:
        """Collect, update and call back until ``total`` joint steps or a callback stops it."""
        team = self.team
        start_time, steps_at_start = time.time(), team.num_timesteps
        iteration = 0
        interrupted = True
        try:
            while team.num_timesteps < total:
                if not self.collect_rollout(callbacks):
                    break
                iteration += 1
                for model in team.models.values():
                    model._update_current_progress_remaining(model.num_timesteps, total)
                if log_interval is not None and iteration % log_interval == 0:
                    elapsed = max(time.time() - start_time, 1e-9)
                    fps = (team.num_timesteps - steps_at_start) / elapsed
                    team.monitor.dump(team.models, iteration, team.num_timesteps, fps)
                    if team.verbose >= 1:
                        print(team.monitor.summary(iteration, team.num_timesteps, fps), flush=True)
                self.train_agents()
                # Team callbacks see every agent updated (and may evaluate on the training env itself).
                keep_going = all([team_cb.on_update() for team_cb in team_callbacks])
                if self.obs is None:
                    self.restart_episodes()
                if not keep_going:
                    break
            interrupted = False
        finally:
            # Also on Ctrl-C or an error: close progress bars and files; then the exception propagates.
            for cb in callbacks:
                cb.on_training_end()
            for team_cb in team_callbacks:
                team_cb.on_training_end(interrupted)
            team.monitor.flush()

    def restart_episodes(self) -> None:
        """Reset every env copy."""
        self.obs, self.states = self.team.joint_env.reset()
        self.observe_inputs(self.obs, self.states)
        self.episode_starts = np.ones(self.team.n_envs, dtype=bool)
        self.team.monitor.reset_episodes()

    # ------------------------------------------------------------------ collection
    def collect_rollout(self, callbacks: list[BaseCallback]) -> bool:
        """:return: False if a callback stopped training during the rollout"""
        team = self.team
        models = list(team.models.values())
        n_steps = models[0].n_steps
        for model, cb in zip(models, callbacks, strict=True):
            model.policy.set_training_mode(False)
            model.rollout_buffer.reset()
            cb.on_rollout_start()
        assert self.obs is not None and self.states is not None
        names = list(team.models)
        actors = StackedActors(models) if team.stack_agents and acting_obstacle(models) is None else None
        for n_step in range(n_steps):
            # What the networks read (the raw arrays unless `normalize` is on).
            obs = {a: m.model_obs(self.obs[a]) for a, m in team.models.items()}
            states = {a: m.model_states(self.states) for a, m in team.models.items()}
            if actors is not None:
                sampled = actors.act([obs[a] for a in names])
            else:
                sampled = [draw(m, obs[a]) for a, m in team.models.items()]
            own = {a: m.executed_actions(act) for (a, m), (act, _) in zip(team.models.items(), sampled, strict=True)}
            step = team.joint_env.step(self.env_actions(own, self.obs))
            dones = step.dones
            agent_infos = team.monitor.track(step, names, step.rewards[:, team._model_env_indices()])
            self.observe_inputs(step.obs, step.states)
            rewards, team_rewards = self.training_rewards(step)
            keep_going = True
            for i, (model, cb) in enumerate(zip(models, callbacks, strict=True)):
                model.num_timesteps += team.n_envs
                cb.update_locals(
                    {
                        "self": model,
                        "team": team,
                        "n_steps": n_step,
                        "actions": sampled[i][0],
                        "new_obs": step.obs[names[i]],
                        "rewards": step.rewards[:, team._env_index[names[i]]],
                        "dones": dones,
                        "infos": agent_infos[i],
                        "rollout_buffer": model.rollout_buffer,
                    }
                )
                # Every agent sees the step before any stops, so all stop at the same num_timesteps.
                keep_going = cb.on_step() and keep_going
            if not keep_going:
                return False
            terminal_joint = None
            if team.reads_next_joint_action and step.truncated.any():
                terminal_joint = self.sample_joint_action(step.terminal_obs)
            for i, (agent, model) in enumerate(team.models.items()):
                model._update_info_buffer(agent_infos[i], dones)
                model.rollout_buffer.add_transition(
                    obs[agent],
                    sampled[i][0],
                    rewards[:, i],
                    team_rewards,
                    self.episode_starts,
                    sampled[i][1],
                    states[agent],
                    step.joint_actions,
                    step.truncated,
                    model.model_states(step.terminal_states),
                    model.model_obs(step.terminal_obs[agent]),
                    terminal_joint,
                )
            self.obs, self.states, self.episode_starts = step.obs, step.states, dones
        self.end_rollout()
        for cb in callbacks:
            cb.update_locals({"team": team})
            cb.on_rollout_end()
        return True

    def observe_inputs(self, obs: dict[str, np.ndarray], states: np.ndarray) -> None:
        """Fold new observations and states into each agent's running statistics (``normalize``)."""
        for agent, model in self.team.models.items():
            if model.normalizer is not None:
                model.normalizer.update_inputs(obs[agent], states)

    def training_rewards(self, step: Any) -> tuple[np.ndarray, np.ndarray]:
        """
        :return: the learners' private rewards ``(n_envs, n_learners)`` and ``r̄`` as they train on them: divided by
            the team's reward scale when ``normalize`` asks for it (:mod:`~sb3_deco.common.agent.normalization`)
        """
        private = step.rewards[:, self.team._model_env_indices()]
        normalizers = [m.normalizer for m in self.team.models.values() if m.normalizer is not None]
        if not normalizers or normalizers[0].ret_rms is None:
            return private, step.team_rewards
        for i, norm in enumerate(normalizers):
            norm.update_returns(private[:, i], step.dones)
        set_team_reward_scale(normalizers)
        return normalizers[0].scale_rewards(private), normalizers[0].scale_rewards(step.team_rewards)

    def env_actions(self, own: dict[str, np.ndarray], obs: dict[str, np.ndarray]) -> list[np.ndarray]:
        """
        :param own: learner -> executed ``(n, ...)`` actions
        :param obs: env agent -> ``(n, *obs_shape)`` observations (the fixed agents act on theirs)
        :return: every env agent's executed actions, in ``possible_agents`` order
        """
        team = self.team
        own = team._all_actions(own)
        out = []
        for i, agent in enumerate(team.env_agents):
            action = own[agent] if agent in own else fixed_action(team.fixed_policies[agent], obs[agent])
            out.append(team.joint_env.executed_action(i, action))
        return out

    def sample_joint_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """:return: ``(n_envs, joint_action_dim)`` a joint action drawn from the current policies at ``obs``"""
        team = self.team
        own = {a: m.executed_actions(draw(m, m.model_obs(obs[a]))[0]) for a, m in team.models.items()}
        return joint_action_vector(team.joint_env.action_spaces, self.env_actions(own, obs))

    # ------------------------------------------------------------------ the end of a rollout and the update
    def end_rollout(self) -> None:
        """Local fits, consensus, then ``r̂`` and the advantages from the mixed parameters (docs/algorithms.md, 2–5)."""
        team = self.team
        assert self.obs is not None and self.states is not None
        models = list(team.models.values())
        for agent, model in team.models.items():
            buf = model.rollout_buffer
            buf.last_obs, buf.last_dones = model.model_obs(self.obs[agent]), self.episode_starts
            buf.last_states = model.model_states(self.states)
        if team.reads_next_joint_action:
            # The next joint action is not sampled yet: draw one, for the critics' bootstrap.
            last_joint = self.sample_joint_action(self.obs)
            for model in models:
                model.rollout_buffer.last_joint_actions = last_joint
            if any(model.joint_compatible_critic for model in models):
                # Every agent's standardised actions under the policies that acted, in the joint action's order.
                joint_z = np.concatenate([model._standardised_rollout_actions() for model in models], axis=2)
                for model in models:
                    model.rollout_buffer.critic_actions = joint_z
        if team.algo_class.uses_reward_estimator:
            team.monitor.record_estimator_error(team.models)
        # The local fits run in `fit_blocks` blocks, each followed by a mixing round; then the remaining rounds
        # only mix (rounds=0: no mixing at all, an ablation).
        consensus = team.consensus
        schedule = RoundSchedule(consensus.rounds if team.algo_class.uses_consensus() else 0, consensus.fit_blocks)
        for r, fits, mixes in schedule:
            if fits:
                local_updates(models, r, schedule.fit_blocks, stack=team.stack_agents)
            if not mixes:
                continue
            vectors = {a: m.consensus_vector() for a, m in team.models.items()}
            mixed = consensus.mix(vectors, rounds=1)  # type: ignore[arg-type]
            for agent, model in team.models.items():
                model.load_consensus_vector(mixed[agent])
            if r == schedule.fit_blocks - 1 and team.logs_disagreement:
                team.monitor.record_disagreement("disagreement_before_mixing", vectors)
        if schedule.rounds > 0 and team.logs_disagreement:
            team.monitor.record_disagreement("consensus_disagreement", mixed)
        finish_rollouts(models, stack=team.stack_agents)

    def train_agents(self) -> None:
        """Step 6 for every agent: one stacked update where the agents are alike, else one ``train()`` each."""
        team = self.team
        models = list(team.models.values())
        if team.stack_agents:
            for model in models:  # the rates this update uses, which stacking needs equal
                model._update_learning_rate(model.policy.optimizer)
            obstacle = stacking_obstacle(models)
            if obstacle is None:
                for model in models:
                    model.policy.set_training_mode(True)
                train_stacked(models)
                return
            if team.verbose >= 1 and obstacle != self.stacking_obstacle:
                print(f"per-agent updates: {obstacle}")
            self.stacking_obstacle = obstacle
        for model in models:
            with model.random_streams():
                model.train()
            # What its update freed goes back before the next one runs, so that the team's peak holds one update's
            # activations, not the heap left by all (a CNN's minibatch holds 0.2 GiB on pistonball's views).
            release_heap()
