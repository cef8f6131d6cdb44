"""Shared machinery of the per-agent Deco learners (Alg. 1 and 2 of the paper, in batched form).

A Deco agent is a real SB3 ``OnPolicyAlgorithm``: it owns its policy, critic, rollout buffer and
optimisers, and saves and loads like any SB3 model. What it cannot do alone is collect data: all
agents act in the same joint env step, and their reward estimators are mixed by consensus between
rollouts. :class:`~sb3_deco.common.team.team.DecoTeam` drives that loop and calls, per rollout:

1. :meth:`DecoOnPolicyAlgorithm.act` and the buffer's ``add_transition`` at every joint step;
2. :meth:`DecoOnPolicyAlgorithm.local_update`: lines 7–8 of Alg. 1/2, the local fits ``λ̃^i, μ̃^i``;
3. :meth:`DecoOnPolicyAlgorithm.consensus_vector` / :meth:`DecoOnPolicyAlgorithm.load_consensus_vector`
   around :meth:`~sb3_deco.common.consensus.manager.ConsensusManager.mix` (line 14);
4. :meth:`DecoOnPolicyAlgorithm.finish_rollout`: ``r̂`` from the mixed ``λ``, critic targets and the
   truncated counterfactual advantage (docs/algorithms.md, steps 4–5);
5. ``train()``: the actor and critic update (step 6).

Unlike the paper's online listing, step 4 uses the parameters after consensus rather than before;
with one rollout per iteration the difference is one mixing step of lag, and using the mixed
``λ`` is what makes every agent's ``r̂`` estimate the team reward.

This module keeps the constructor, SB3's hooks and the views of the agent's spaces. The rest is in modules
whose functions take the learner, bound here as methods under their former names: the settings' checks and
``_setup_model`` (:mod:`~sb3_deco.common.agent.setup`), the reward estimator, its fits and the consensus vector
(:mod:`~sb3_deco.common.estimation.estimator`), the critic targets and ``train``'s minibatches
(:mod:`~sb3_deco.common.agent.update`; the update's loop is :mod:`~sb3_deco.common.agent.update_loop`).
"""

from __future__ import annotations

import dataclasses
import io
import pathlib
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import obs_as_tensor

from sb3_deco.common import param_checks
from sb3_deco.common.agent import divergence
from sb3_deco.common.agent import rng as agent_rng
from sb3_deco.common.agent import setup as agent_setup
from sb3_deco.common.agent import update as agent_update
from sb3_deco.common.agent.buffers import DecoRolloutBuffer
from sb3_deco.common.agent.critics import CompatibleQCritic
from sb3_deco.common.agent.divergence import DIVERGENCE_ADVICE as DIVERGENCE_ADVICE
from sb3_deco.common.agent.divergence import TrainingDivergedError as TrainingDivergedError
from sb3_deco.common.agent.load_checks import check_model_file
from sb3_deco.common.agent.normalization import AgentNormalizer, normalize_config
from sb3_deco.common.agent.policies import DecoCnnPolicy, DecoPolicy
from sb3_deco.common.agent.setup import CRITIC_INPUTS as CRITIC_INPUTS
from sb3_deco.common.agent.setup import CRITIC_SEED_OFFSET as CRITIC_SEED_OFFSET
from sb3_deco.common.agent.setup import OBJECTIVES as OBJECTIVES
from sb3_deco.common.agent.setup import Q_ADVANTAGES as Q_ADVANTAGES
from sb3_deco.common.agent.update_loop import run_update
from sb3_deco.common.estimation import estimator as estimation
from sb3_deco.common.estimation.config import MU_SOURCES as MU_SOURCES
from sb3_deco.common.estimation.config import EstimatorConfig, resolve_estimator_config
from sb3_deco.common.estimation.estimator import Estimator
from sb3_deco.common.schedules import deprecated_warmup
from sb3_deco.common.utils import flat_dim

SelfDeco = TypeVar("SelfDeco", bound="DecoOnPolicyAlgorithm")


class DecoOnPolicyAlgorithm(OnPolicyAlgorithm):
    """
    Base class of one networked agent's learner. Subclasses pick the critic (``critic_kind``) and
    which reward drives it.

    :param policy: the policy model to use (``"MlpPolicy"`` or a :class:`DecoPolicy` subclass)
    :param env: the agent's VecEnv view, given by :class:`~sb3_deco.common.team.team.DecoTeam`
        (:class:`~sb3_deco.common.vec_env.agent_view.AgentVecEnv`), which also carries the agent's place in the team:
        the global state's space ``state_space``, every agent's action space ``joint_action_spaces``, ``agent_index``
    :param learning_rate: actor learning rate: constant, a schedule of the progress remaining, or a
        :class:`~sb3_deco.common.schedules.StepDecay` on the step count (the paper's ``β_t = 1/t^0.95``)
    :param critic_learning_rate: critic learning rate, of the same kinds; the actor's when None
    :param n_steps: steps per environment copy in a rollout
    :param batch_size: minibatch size of the actor-critic update
    :param n_epochs: epochs of the actor-critic update per rollout
    :param critic_epochs: further epochs per rollout that train only the critic, after the actor-critic ones
        (0: none, as in SB3; teams with them update agent by agent)
    :param gamma: discount factor (``objective="discounted"``); ignored, i.e. 1, for ``"average"``
    :param gae_lambda: TD(λ)/GAE factor of the critic targets and advantages
    :param clip_range: PPO clipping parameter; ``None`` gives the paper's plain actor step
        ``θ ← θ + β Ã ∇ log π``
    :param normalize_advantage: normalise the advantages in each minibatch
    :param ent_coef: entropy bonus coefficient
    :param vf_coef: weight of the critic loss in the joint loss
    :param max_grad_norm: gradient clipping norm of the actor-critic update
    :param objective: ``"discounted"`` (γ and episode boundaries) or ``"average"`` (relative values with
        ``r − μ``, the paper's setting)
    :param critic_input: ``"state"`` (the global state ``s``, default) or ``"obs"`` (the agent's own observation)
    :param estimator: the reward estimators' settings (:class:`~sb3_deco.common.estimation.config.EstimatorConfig`,
        or a dict of its fields): their networks, fits, replay, ``μ``'s rate and the seed of the shared ``λ``. The
        former flat keywords (``estimator_learning_rate=``, ``estimator_kwargs=``, ``mu_learning_rate=``, ...) are
        still taken, with a ``DeprecationWarning``
    :param normalize: running normalisation of the actor's observation, the global state and the rewards (off by
        default): ``True``, or a dict of some of ``obs``, ``reward``, ``clip_obs``, ``clip_reward``, ``epsilon``
        (:mod:`~sb3_deco.common.agent.normalization`); the statistics are saved with the agent and used by ``predict``
    :param n_baseline_samples: Q critics with Box actions: actions sampled from ``π^i`` for the Monte-Carlo
        counterfactual baseline ``mean_m Q(s, b_m)`` (and for expected-value bootstraps)
    :param q_advantage: Q variants: the first term of Eq. 5's advantage, ``"critic"`` (``Q(s, a^i)``, Eq. 5 as
        written), ``"return"`` (its TD(λ) target) or ``"auto"`` (the library's choice: ``"return"`` for every
        action type and critic, from the studies in docs/decisions.md; see :class:`~sb3_deco.QDeco`), or
        ``"estimate"``: ``Q̃^i = r̂ + F^i``, the step's counterfactual from the reward estimate and a critic ``F^i``
        of what follows (Q-Deco only; not the paper's)
    :param stats_window_size: window of the episode statistics
    :param target_kl: SB3 PPO's KL early stop: the update's epochs end for an agent at the first minibatch whose
        approximate KL to the rollout's policy exceeds ``1.5 * target_kl`` (that minibatch takes no step). None
        (default): no limit. (In the place of the learner's former ``tensorboard_log``, so that the arguments
        after it keep their positions.)
    :param policy_kwargs: keyword arguments of the policy
    :param verbose: verbosity
    :param seed: seed of this agent's networks (the team gives ``seed + i``)
    :param device: torch device
    :param _init_setup_model: build the networks at construction
    :param deprecated: the former flat keywords of ``estimator`` (see there); ``actor_warmup_steps=T0``, now
        ``learning_rate=Warmup(rate, T0)`` (:class:`~sb3_deco.common.schedules.Warmup`); and ``tensorboard_log``,
        which has no effect: the team points every learner's logger (``DecoTeam(tensorboard_log=...)``)
    """

    policy_aliases: ClassVar[dict[str, type[DecoPolicy]]] = {"MlpPolicy": DecoPolicy, "CnnPolicy": DecoCnnPolicy}  # type: ignore[assignment]
    rollout_buffer: DecoRolloutBuffer
    policy: DecoPolicy  # type: ignore[assignment]

    #: ``"q"``: a critic with one output per own action; ``"v"``: a state-value critic.
    critic_kind: ClassVar[str] = "q"
    #: Whether the agent fits the global reward estimator ``R(s, a; λ)``.
    uses_reward_estimator: ClassVar[bool] = True
    #: What the agent's consensus vector holds, in order: ``"estimator"`` (λ), ``"mu"``, ``"critic"``.
    consensus_on: ClassVar[tuple[str, ...]] = ("estimator", "mu")
    #: The critic's reward: ``"estimate"`` (``r̂ = R(s, a; λ^i)``), ``"team"`` (the true ``r̄``, Central
    #: baselines only) or ``"private"`` (the agent's own ``r^i``).
    reward_source: ClassVar[str] = "estimate"
    #: A Q critic on the joint action ``Q(s, (b, a^{-i}))`` (COMA-style), instead of the truncated ``Q̃(s, b)``.
    joint_critic: ClassVar[bool] = False
    #: All agents of a team use agent 0's critic (the Central baselines).
    shares_critic: ClassVar[bool] = False
    #: Action spaces the algorithm supports (BenchMARL-style capability flag).
    supported_action_spaces_: ClassVar[tuple[type[spaces.Space], ...]] = (spaces.Discrete,)

    # Set by agent_setup.setup_model and the estimation functions (the estimator's only where one is used).
    critic_lr_schedule: Schedule
    clip_range_schedule: Schedule | None
    policy_class_path: str
    algorithm_class_path: str
    #: The team-reward estimator ``R(s, a; λ)``: network, optimiser, replay, fit data (None without one).
    estimator: Estimator | None
    #: The class of the learner's estimators (a subclass changes what an estimator is, for every Deco learner).
    estimator_class: ClassVar[type[Estimator]] = Estimator

    def __init__(
        self,
        policy: str | type[DecoPolicy],
        env: GymEnv | None,
        learning_rate: float | Schedule = 3e-4,
        critic_learning_rate: float | Schedule | None = 1e-3,
        n_steps: int = 128,
        batch_size: int = 256,
        n_epochs: int = 4,
        gamma: float = 0.99,
        gae_lambda: float = 0.95,
        clip_range: float | Schedule | None = 0.2,
        normalize_advantage: bool = True,
        ent_coef: float = 0.01,
        vf_coef: float = 0.5,
        max_grad_norm: float = 0.5,
        objective: str = "discounted",
        critic_input: str = "state",
        estimator: EstimatorConfig | dict[str, Any] | None = None,
        normalize: bool | dict[str, Any] | None = False,
        n_baseline_samples: int = 16,
        critic_epochs: int = 0,
        q_advantage: str = "auto",
        stats_window_size: int = 100,
        target_kl: float | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
        **deprecated: Any,
    ):
        # Out-of-range numbers fail here, by name, not in the middle of a rollout.
        learning_rate = deprecated_warmup(learning_rate, deprecated, type(self).__name__)
        tensorboard_log = agent_setup.deprecated_tensorboard_log(deprecated, type(self).__name__)
        param_checks.check_learner_numbers(locals())
        super().__init__(
            policy,  # type: ignore[arg-type]
            env,  # type: ignore[arg-type]
            learning_rate=learning_rate,
            n_steps=n_steps,
            gamma=gamma,
            gae_lambda=gae_lambda,
            ent_coef=ent_coef,
            vf_coef=vf_coef,
            max_grad_norm=max_grad_norm,
            use_sde=False,
            sde_sample_freq=-1,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        config = resolve_estimator_config(estimator, deprecated, type(self).__name__)
        agent_setup.check_settings(self, objective, critic_input)
        self.critic_learning_rate = critic_learning_rate
        self.batch_size = batch_size
        self.n_epochs = n_epochs
        self.clip_range = clip_range
        self.target_kl = target_kl
        self.normalize_advantage = normalize_advantage
        self.objective = objective
        self.critic_input = critic_input
        #: The reward estimators' settings; a learner built alone draws ``λ`` from seed 0.
        self.estimator_config = config if config.seed is not None else dataclasses.replace(config, seed=0)
        self.normalize = normalize_config(normalize)
        agent_setup.check_reward_settings(self, q_advantage)
        #: Running statistics of the inputs and rewards (None unless ``normalize``); kept by a reload.
        self.normalizer: AgentNormalizer | None = None
        self.n_baseline_samples = n_baseline_samples
        self.critic_epochs = critic_epochs
        self.q_advantage = q_advantage
        #: The agent's average-reward estimate ``μ^i`` (mixed by consensus in the Deco variants).
        self.mu = 0.0
        #: False for agents whose critic is agent 0's (shared critic): only its owner trains it.
        self.trains_critic = True
        #: This agent's own (torch, numpy) random states, or None to draw from the global streams as SB3 does
        #: (:meth:`own_random_streams`).
        self._rng_streams: tuple[th.Tensor, dict[str, Any]] | None = None
        # The team's view of the env carries the agent's place in the team (AgentVecEnv).
        self.state_space: spaces.Space | None = getattr(env, "state_space", None)
        joint_action_spaces = getattr(env, "joint_action_spaces", None)
        self.joint_action_spaces = list(joint_action_spaces) if joint_action_spaces is not None else None
        self.agent_index: int = getattr(env, "agent_index", 0)
        if env is not None:
            if self.state_space is None or self.joint_action_spaces is None:
                raise ValueError(
                    f"{type(self).__name__} needs the global state and joint action spaces: build it through "
                    "sb3_deco.DecoTeam(...), or give it an env with state_space, joint_action_spaces and agent_index "
                    "(as sb3_deco.common.vec_env.agent_view.AgentVecEnv has)"
                )
            self._check_spaces()
            if _init_setup_model:  # not for load's placeholder, whose settings are the defaults
                param_checks.warn_truncated_minibatch(batch_size, n_steps, self.n_envs, type(self).__name__)
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ set-up (agent_setup)
    _check_spaces = agent_setup.check_spaces

    @classmethod
    def uses_consensus(cls) -> bool:
        """:return: whether the agent exchanges anything with its neighbours"""
        return len(cls.consensus_on) > 0

    @classmethod
    def supports_action_space(cls, space: spaces.Space) -> bool:
        """:return: whether this algorithm can train an agent with this action space"""
        return isinstance(space, cls.supported_action_spaces_)

    @property
    def state_dim(self) -> int:
        assert self.state_space is not None
        return flat_dim(self.state_space)

    @property
    def joint_action_dim(self) -> int:
        assert self.joint_action_spaces is not None
        return sum(flat_dim(sp) for sp in self.joint_action_spaces)

    @property
    def _gae_gamma(self) -> float:
        return 1.0 if self.objective == "average" else float(self.gamma)

    @property
    def _q_takes_action(self) -> bool:
        # A Q critic on a Box action reads the action; on a Discrete one it has one output per action.
        return self.critic_kind == "q" and not isinstance(self.action_space, spaces.Discrete)

    _critic_input_dim = agent_setup.critic_input_dim

    @property
    def reads_next_joint_action(self) -> bool:
        """Whether its bootstraps read a joint action at the next state: a joint critic's, and ``Q̃^i = r̂ + F^i``'s
        with ``q_advantage="estimate"`` (``r̂`` reads the joint action)."""
        return self.joint_critic or self.q_advantage == "estimate"

    @property
    def joint_compatible_critic(self) -> bool:
        """Whether the critic is a joint ``Q(s, z^1, ..., z^N)`` on every agent's standardised action."""
        return self.joint_critic and isinstance(getattr(self.policy, "critic", None), CompatibleQCritic)

    @property
    def _own_block(self) -> slice:
        """Columns of this agent's action in the flat joint action."""
        return agent_update.own_block(self)

    substitute_own_action = agent_update.substitute_own_action
    _critic_output_dim = agent_setup.critic_output_dim
    _setup_model = agent_setup.setup_model

    # The reward estimator (estimation.Estimator); its network and optimiser under the names the saved zips use.
    _setup_estimators = estimation.setup_estimators

    reward_estimator: th.nn.Module = estimation.estimator_part(
        "estimator", "network", "``estimator``'s network, R(s, a; λ^i)."
    )
    estimator_optimizer = estimation.estimator_part("estimator", "optimizer", "The optimiser of ``estimator``.")

    def save(self, path: str | pathlib.Path | io.BufferedIOBase, *args: Any, **kwargs: Any) -> None:
        """SB3's ``save``, with the estimator config written as a dict of its fields (plain data where they are)."""
        config = self.estimator_config
        self.__dict__["estimator_config"] = config.to_dict()
        try:
            super().save(path, *args, **kwargs)
        finally:
            self.estimator_config = config

    def _excluded_save_params(self) -> list[str]:
        # The estimator objects, rebuilt from the config (estimation.UNSAVED_ATTRIBUTES), and the random
        # streams, which the team's checkpoints write apart.
        return [*super()._excluded_save_params(), *estimation.UNSAVED_ATTRIBUTES, "_rng_streams"]

    # ------------------------------------------------------------ random streams (agent_rng)
    own_random_streams = agent_rng.own_random_streams

    @property
    def random_state(self) -> tuple[th.Tensor, dict[str, Any]] | None:
        """:return: the state of this agent's own streams (None when it draws from the global ones)"""
        return self._rng_streams

    random_streams = agent_rng.random_streams

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts = ["policy", "policy.optimizer"]
        if self.uses_reward_estimator:
            state_dicts += ["reward_estimator", "estimator_optimizer"]
        return state_dicts, []

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfDeco],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfDeco:
        """SB3's ``load``, refusing first an incomplete zip or a file saved by another algorithm class (naming it)."""
        check_model_file(cls, path)
        return super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)

    def learn(  # type: ignore[override]
        self: SelfDeco,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str = "run",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfDeco:
        raise ValueError(
            f"{type(self).__name__} is one agent of a networked team and cannot learn alone: all agents act "
            "in the same joint env step and mix their reward estimators by consensus. Use "
            f"sb3_deco.DecoTeam({type(self).__name__}, env_factory, graph).learn(...) instead"
        )

    # ------------------------------------------------------------ rollout hooks
    def act(self, obs: np.ndarray) -> tuple[np.ndarray, th.Tensor]:
        """
        Sample this agent's actions for a vector step.

        :param obs: ``(n_envs, *obs_shape)`` observations
        :return: the actions as numpy and their log-probabilities
        """
        with th.no_grad():
            actions, log_probs = self.policy(obs_as_tensor(obs, self.device))
        return actions.cpu().numpy(), log_probs

    def _tensor(self, array: np.ndarray) -> th.Tensor:
        return th.as_tensor(array, device=self.device)

    _estimator_inputs = estimation.estimator_inputs
    predict_team_reward = estimation.predict_team_reward
    _estimate_team_reward = estimation.estimate_team_reward

    def model_obs(self, obs: np.ndarray) -> np.ndarray:
        """:return: this agent's observation (one or a batch) as its actor reads it (normalised if asked)"""
        return obs if self.normalizer is None else self.normalizer.obs(obs)

    def model_states(self, states: np.ndarray) -> np.ndarray:
        """:return: global states ``(n, state_dim)`` as the critics and estimators read them"""
        return states if self.normalizer is None else self.normalizer.state(states)

    def predict(  # type: ignore[override]
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """SB3's ``predict``, on the observation normalised with the saved statistics when ``normalize`` is on."""
        if self.normalizer is not None and not isinstance(observation, dict):
            observation = self.model_obs(observation)
        return super().predict(observation, state, episode_start, deterministic)

    # ------------------------------------------------------------ the local fits and consensus (estimation)
    local_update = estimation.local_update
    _local_fit_data = estimation.local_fit_data
    _record_local_fit = estimation.record_local_fit

    @property
    def _step(self) -> int:
        """The step count ``t`` of :class:`~sb3_deco.common.schedules.StepDecay` rates: steps per env copy so far."""
        return self.num_timesteps // max(self.n_envs, 1)

    reserve_replay = estimation.reserve_replay
    _consensus_parts = estimation.consensus_parts
    consensus_vector = estimation.consensus_vector
    load_consensus_vector = estimation.load_consensus_vector

    # ------------------------------------------------------------ rollout-end targets (agent_update)
    _training_rewards = agent_update.training_rewards
    _critic_x = agent_update.critic_x

    def finish_rollout(self) -> None:
        """Steps 4–5 of the rollout (docs/algorithms.md): estimated rewards, critic targets, the actor's advantages."""
        raise NotImplementedError

    _gae = agent_update.gae
    _shift_reward = agent_update.shift_reward

    # ------------------------------------------------------------------ update (agent_update)
    def _update_learning_rate(self, optimizers: Any) -> None:  # type: ignore[override]
        agent_update.update_learning_rate(self)

    encode_own_actions = agent_update.encode_own_actions
    executed_actions = agent_update.executed_actions
    q_values = agent_update.q_values
    _critic_batch_input = agent_update.critic_batch_input
    _standardised_rollout_actions = agent_update.standardised_rollout_actions
    _optimized_parameters = agent_update.optimized_parameters
    _record_train = agent_update.record_train

    def train(self) -> None:
        """
        SB3's ``train()``, step 6: ``n_epochs`` passes of policy-gradient steps on the advantages (PPO-clip, or the
        plain step without ``clip_range``) with the critic's MSE, then ``critic_epochs`` passes on the critic
        alone. The loop is :func:`~sb3_deco.common.agent.update_loop.run_update`, on this agent's minibatches; a team of
        alike agents runs the same loop on all of theirs at once (:mod:`~sb3_deco.common.agent.stacked_update`).
        """
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        run_update([self], agent_update.AgentMinibatches(self))

    @property
    def agent_name(self) -> str:
        """The agent's name in the env (``agent <index>`` when the model has no team view)."""
        return str(getattr(self.env, "agent", f"agent {self.agent_index}"))

    check_finite = divergence.check_finite
