"""A Deco learner's reward estimator as an object: :class:`Estimator`, and the learner's hooks that drive it.

An :class:`Estimator` owns one reward model and everything its local fit and consensus need: the network (built by
the architecture its :class:`~sb3_deco.common.estimation.config.EstimatorConfig` names, from a seed shared by the
team), its optimiser, the reward replay, the rollout's fit data and the columns of the joint action it reads. The
team-reward ``R(s, a; λ)`` of every Deco learner is one (``model.estimator``); V-Deco's truncated ``R(s, a^i; ζ)``
is a second instance of the same class (``model.truncated``). The stacked fit of alike agents
(:mod:`~sb3_deco.common.team.fits`) takes a list of them.

To change what an estimator is, subclass :class:`Estimator` (a learner builds ``estimator_class``) or add an entry
to :data:`ARCHITECTURES`; to change what consensus mixes of it, override :meth:`Estimator.consensus_vector` and
:meth:`Estimator.load_consensus_vector`.

The functions after the class are the learner's hooks (bound in
:class:`~sb3_deco.common.agent.base_algorithm.DecoOnPolicyAlgorithm` under the same names, the private ones with a
leading underscore): they read the rollout buffer and the average reward ``μ``, which are the learner's, and hand the
estimator its data (lines 7–8 of Alg. 1 and 2, and line 14's consensus vector). They take the learner as an
:class:`~sb3_deco.common.estimation.protocol.EstimatingLearner`, the part of it they use.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, TypeAlias

import numpy as np
import torch as th
from gymnasium import spaces
from torch import nn

from sb3_deco.common.estimation.columns import estimator_columns
from sb3_deco.common.estimation.config import EstimatorConfig
from sb3_deco.common.estimation.linear_features import FeatureTableRegressor
from sb3_deco.common.estimation.networks import AgentPooledEstimator, RewardEstimator, fit_regression
from sb3_deco.common.schedules import rate_at
from sb3_deco.common.utils import flat_dim, track_average

if TYPE_CHECKING:
    from sb3_deco.common.estimation.protocol import EstimatingLearner

    #: The learner these functions take: a :class:`~sb3_deco.common.agent.base_algorithm.DecoOnPolicyAlgorithm`,
    #: whose methods they are, as the part of it they use (a protocol: base_algorithm imports this module).
    Learner: TypeAlias = "EstimatingLearner[Estimator]"

#: What this module keeps on the learner that its saved zip leaves out: the estimators are rebuilt from the saved
#: config, their networks and optimisers are saved as state dicts, and the reward replay is training data.
UNSAVED_ATTRIBUTES = ("estimator",)


# ------------------------------------------------------------------ the networks an estimator can be
def _mlp(config: EstimatorConfig, input_dim: int, estimator: Estimator) -> RewardEstimator:
    return RewardEstimator(input_dim, config.net_arch, config.activation_fn)


def _pooled(config: EstimatorConfig, input_dim: int, estimator: Estimator) -> RewardEstimator:
    if not estimator.joint:  # R(s, a^i; ζ) reads one agent's action: nothing to pool
        return _mlp(config, input_dim, estimator)
    n = len(estimator.action_spaces)
    action_blocks = {flat_dim(sp) for sp in estimator.action_spaces}
    if len(action_blocks) != 1 or estimator.state_dim % n != 0:
        raise ValueError(
            "the 'pooled' estimator needs interchangeable agents: equal action spaces and a global state made "
            f"of {n} equal blocks (got state size {estimator.state_dim} and action sizes {sorted(action_blocks)})"
        )
    return AgentPooledEstimator(n, estimator.state_dim // n, action_blocks.pop(), config.net_arch, config.activation_fn)


def _features(config: EstimatorConfig, input_dim: int, estimator: Estimator) -> RewardEstimator:
    # Linear on feature tables (paper Sec. 5.1): φ(s, a) for R(s, a; λ), f^i(s, a^i) for R(s, a^i; ζ).
    key = "joint_features" if estimator.joint else "own_features"
    table = config.architecture_kwargs.get(key)
    own_space = estimator.action_spaces[estimator.agent_index]
    if table is None or not isinstance(own_space, spaces.Discrete):
        raise ValueError(
            f"the 'features' estimator needs Discrete actions and architecture_kwargs[{key!r}]: "
            "(S, A^N, K) joint features, or (N, S, A, L) own-action features"
        )
    table = np.asarray(table)
    if not estimator.joint:
        table = table[estimator.agent_index]
    return FeatureTableRegressor(table, int(own_space.n))


#: ``EstimatorConfig.architecture`` -> the function that builds the network (from the config, the input size and
#: the estimator, whose spaces it may read), called under the estimator's seed.
ARCHITECTURES: dict[str, Callable[[EstimatorConfig, int, Estimator], RewardEstimator]] = {
    "mlp": _mlp,
    "pooled": _pooled,
    "features": _features,
}


class Estimator:
    """
    One reward estimator of one agent: ``R(s, a; λ)`` on the state and the joint action (``joint=True``), or
    ``R(s, a^i; ζ)`` on the state and the agent's own action.

    :param config: its settings
    :param state_dim: the global state's size
    :param action_spaces: every agent's action space, in agent order
    :param agent_index: the agent's index
    :param seed: seed of the initial parameters (shared by all agents for ``λ``, so that averaging is meaningful)
    :param device: torch device
    :param joint: the team-reward estimator on the joint action (else one on the own action)
    """

    def __init__(
        self,
        config: EstimatorConfig,
        state_dim: int,
        action_spaces: Sequence[spaces.Space],
        agent_index: int,
        seed: int,
        device: th.device,
        joint: bool = True,
    ):
        self.config, self.joint, self.device = config, joint, device
        self.state_dim, self.action_spaces, self.agent_index = state_dim, list(action_spaces), agent_index
        if joint:
            self.own_columns, self.neighbour_columns, action_dim = estimator_columns(config, action_spaces, agent_index)
        else:
            self.own_columns, self.neighbour_columns = None, np.zeros((0, 0), dtype=np.int64)
            action_dim = flat_dim(self.action_spaces[agent_index])
        self.input_dim = state_dim + action_dim
        # A private RNG scope: every agent's λ starts from the same values (one shared seed), without disturbing
        # the global stream that seeds the rest of the agent.
        with th.random.fork_rng(devices=[]):
            th.manual_seed(seed)
            network = ARCHITECTURES[config.architecture](config, self.input_dim, self)
        if network.input_dim != self.input_dim:
            raise ValueError(
                f"the {config.architecture!r} reward estimator reads {network.input_dim} inputs, not {self.input_dim}"
            )
        if config.step == "nlms":
            network.sample_gradient_sq_norm(th.zeros(1, self.input_dim))  # refuses a model without a closed form
        #: The reward model.
        self.network = network.to(device)
        # The config resolved its form's defaults when it was made.
        assert config.learning_rate is not None and config.epochs is not None
        #: The fit's step size (constant or ``StepDecay``) and passes per rollout.
        self.learning_rate, self.epochs = config.learning_rate, config.epochs
        #: Its optimiser.
        optimizer_class: Any = config.optimizer_class  # every torch optimiser takes lr, which Optimizer does not
        self.optimizer: th.optim.Optimizer = optimizer_class(
            self.network.parameters(), lr=rate_at(self.learning_rate, 1), **config.optimizer_kwargs
        )
        #: The reward replay (``{"inputs", "targets", "pos", "size"}``; None until written, and without one).
        self.replay: dict[str, Any] | None = None
        #: The rows the replay grows to at once (:meth:`reserve_replay`).
        self.replay_reserve = 0
        #: The inputs and targets of this rollout's fit.
        self.fit_data: tuple[th.Tensor, th.Tensor] | None = None
        #: ``form="terms"``: the neighbours' estimators, whose terms this agent's estimate of ``r̄`` adds
        #: (:func:`~sb3_deco.common.team.builder.link_reward_terms` sets them; their parameters are what crosses an
        #: edge)
        self.peers: list[Estimator] = []

    # ------------------------------------------------------------------ inputs and estimates
    def actions(self, joint_actions: np.ndarray) -> np.ndarray:
        """
        :param joint_actions: ``(n, joint_action_dim)`` joint actions
        :return: what the estimator reads of them (all of them by default)
        """
        if self.own_columns is None:
            return joint_actions
        own = joint_actions[:, self.own_columns]
        if self.joint and self.config.form == "terms":
            return own
        if not self.config.neighbours:
            return np.concatenate([own, np.zeros_like(own)], axis=1)
        return np.concatenate([own, joint_actions[:, self.neighbour_columns].mean(axis=1)], axis=1)

    def inputs(self, states: np.ndarray, joint_actions: np.ndarray) -> th.Tensor:
        """
        :param states: ``(n, state_dim)`` global states as the networks read them
        :param joint_actions: ``(n, joint_action_dim)`` joint actions
        :return: ``(n, input_dim)`` the estimator's inputs ``[s, a]``
        """
        return th.as_tensor(np.concatenate([states, self.actions(joint_actions)], axis=1), device=self.device)

    def predict(self, x: th.Tensor) -> np.ndarray:
        """
        :param x: ``(n, input_dim)`` inputs
        :return: ``(n,)`` the estimates, without gradients
        """
        with th.no_grad():
            return self.network(x).cpu().numpy()

    def team_estimate(self, states: np.ndarray, joint_actions: np.ndarray, mean_reward: float) -> np.ndarray:
        """
        This agent's estimate ``r̂^i`` of the team reward ``r̄``. For ``form="joint"``: ``R(s, a; λ^i)``. For
        ``form="terms"``: ``(1/N) (Σ_{j ∈ N_i} R_j(s, a^{N_j}) + (N − |N_i|) μ)``, its own term and its
        neighbours' (:attr:`peers`), the terms its action does not enter replaced by the mean reward.

        :param states: ``(n, state_dim)`` global states as the networks read them
        :param joint_actions: ``(n, joint_action_dim)`` joint actions
        :param mean_reward: ``μ``, what stands for each term outside the neighbourhood (``form="terms"`` only)
        :return: ``(n,)`` the estimates
        """
        estimate = self.predict(self.inputs(states, joint_actions))
        if not self.joint or self.config.form == "joint":
            return estimate
        for peer in self.peers:
            estimate = estimate + peer.predict(peer.inputs(states, joint_actions))
        n = len(self.action_spaces)
        return (estimate + (n - 1 - len(self.peers)) * mean_reward) / n

    # ------------------------------------------------------------------ the local fit
    def set_rate(self, step: int) -> None:
        """:param step: the step count that a ``StepDecay`` learning rate reads"""
        for group in self.optimizer.param_groups:
            group["lr"] = rate_at(self.learning_rate, step)

    @property
    def fit_settings(self) -> tuple[int, float | None, bool]:
        """The minibatch size, gradient clip and whether steps are normalised LMS, as the fit functions take them."""
        return self.config.batch_size, self.config.max_grad_norm, self.config.step == "nlms"

    def fit(self, inputs: th.Tensor, targets: th.Tensor, n_samples: int) -> float:
        """
        Minibatch regression of the network on ``(inputs, targets)`` from its current (consensus) parameters.

        :param inputs: ``(n, input_dim)``
        :param targets: ``(n,)``
        :param n_samples: how many samples to draw in all
        :return: the mean squared error over the samples drawn
        """
        batch_size, max_grad_norm, normalized = self.fit_settings
        return fit_regression(
            self.network, self.optimizer, inputs, targets, n_samples, batch_size, max_grad_norm, normalized=normalized
        )

    def remember(self, inputs: th.Tensor, targets: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """
        Write samples into the reward replay, a ring of ``buffer_size`` samples (the oldest are overwritten; the fit
        samples uniformly, so order does not matter), and return its filled part.

        The ring's storage grows with use (doubling, up to ``buffer_size`` rows) instead of being allocated whole at
        the first rollout: a short run holds only what it wrote, and the filled part, hence every fit, is the same.

        :param inputs: ``(n, input_dim)`` the rollout's estimator inputs
        :param targets: ``(n,)`` their reward targets
        :return: the replay's filled inputs and targets (the rollout's own when the replay is off)
        """
        capacity = self.config.buffer_size
        if capacity <= 0:
            return inputs, targets
        replay = self.replay
        if replay is None:
            replay = {"inputs": inputs[:0].clone(), "targets": targets[:0].clone(), "pos": 0, "size": 0}
            self.replay = replay
        n = min(len(inputs), capacity)
        needed = min(capacity, replay["size"] + n)
        if len(replay["inputs"]) < needed:
            # Sized for the rest of the budget where the team said it (reserve_replay), else doubled.
            reserved = self.replay_reserve
            rows = min(capacity, max(needed, reserved if reserved >= needed else 2 * len(replay["inputs"])))
            for key in ("inputs", "targets"):
                old = replay[key]
                grown = th.zeros((rows, *old.shape[1:]), dtype=old.dtype, device=old.device)
                grown[: len(old)] = old
                replay[key] = grown
        rows = (replay["pos"] + th.arange(n, device=inputs.device)) % capacity
        replay["inputs"][rows] = inputs[-n:]
        replay["targets"][rows] = targets[-n:]
        replay["pos"] = (replay["pos"] + n) % capacity
        replay["size"] = min(replay["size"] + n, capacity)
        return replay["inputs"][: replay["size"]], replay["targets"][: replay["size"]]

    def replay_rows(self, samples: int = 0) -> int:
        """:return: the rows of the replay once ``samples`` more are written (0 without a replay)"""
        size = 0 if self.replay is None else int(self.replay["size"])
        return min(self.config.buffer_size, size + int(samples)) if self.config.buffer_size > 0 else 0

    def reserve_replay(self, samples: int) -> None:
        """
        :param samples: how many more samples this learn() will write into the replay: its storage grows once to
            hold them (up to ``buffer_size``), instead of doubling as it fills
        """
        size = 0 if self.replay is None else int(self.replay["size"])
        self.replay_reserve = min(self.config.buffer_size, size + int(samples))

    # ------------------------------------------------------------------ consensus (line 14)
    def consensus_vector(self) -> th.Tensor:
        """
        :return: this estimator's part of the agent's consensus vector: its parameters (``λ``); nothing for
            ``form="terms"``, whose term each agent fits to its own reward alone
        """
        if self.joint and self.config.form == "terms":
            return th.zeros(0, device=self.device)
        return self.network.parameters_vector()

    def load_consensus_vector(self, vector: th.Tensor) -> None:
        """:param vector: the mixed part, in :meth:`consensus_vector` layout"""
        if vector.numel() > 0 or self.network.parameters_vector().numel() == 0:
            self.network.load_parameters_vector(vector)


# ------------------------------------------------------------------ the learner's hooks
def estimator_part(owner: str, part: str, doc: str) -> Any:
    """
    A learner's read-only attribute for a part of one of its estimators, under the name its saved zips use
    (``reward_estimator`` for ``estimator.network``): SB3 saves and loads state dicts by attribute name.

    :param owner: the learner's attribute that holds the :class:`Estimator` (``"estimator"``, ``"truncated"``)
    :param part: the estimator's attribute (``"network"``, ``"optimizer"``)
    :param doc: the attribute's docstring
    :return: the property; it raises AttributeError on a learner without that estimator
    """

    def get(model: Learner) -> Any:
        estimator = getattr(model, owner, None)
        if estimator is None:
            raise AttributeError(f"{type(model).__name__} has no {owner} estimator")
        return getattr(estimator, part)

    return property(get, doc=doc)


def setup_estimators(model: Learner) -> None:
    """Build the team-reward estimator ``R(s, a; λ)`` (``model.estimator``), for learners that use one."""
    model.estimator = None
    if model.uses_reward_estimator:
        # The learner's constructor, or the team, gives the config its seed.
        assert model.joint_action_spaces is not None and model.estimator_config.seed is not None
        model.estimator = model.estimator_class(
            model.estimator_config,
            model.state_dim,
            model.joint_action_spaces,
            model.agent_index,
            model.estimator_config.seed,
            model.device,
        )


def estimator_inputs(model: Learner) -> th.Tensor:
    """:return: ``(n_steps * n_envs, input_dim)`` the estimator's inputs ``[s, a]`` on the rollout"""
    buf = model.rollout_buffer
    assert model.estimator is not None
    return model.estimator.inputs(buf.flat("states"), buf.flat("joint_actions"))


def predict_team_reward(model: Learner, states: np.ndarray, joint_actions: np.ndarray) -> np.ndarray:
    """
    :param states: ``(n, state_dim)`` flat global states, as the env gives them
    :param joint_actions: ``(n, joint_action_dim)`` joint actions
    :return: ``R(s, a; λ^i)``, this agent's estimate of the team reward, in the env's reward units
    """
    estimate = model._estimate_team_reward(model.model_states(states), joint_actions)
    if model.normalizer is not None and model.normalizer.ret_rms is not None:
        estimate = estimate * model.normalizer.reward_scale
    return estimate


def estimate_team_reward(model: Learner, states: np.ndarray, joint_actions: np.ndarray) -> np.ndarray:
    """
    :param states: ``(n, state_dim)`` global states as the networks read them
    :param joint_actions: ``(n, joint_action_dim)`` joint actions
    :return: ``R(s, a; λ^i)`` in training reward units
    """
    estimator = model.estimator
    assert estimator is not None
    if estimator.config.form == "terms":
        return estimator.team_estimate(states.astype(np.float32), joint_actions.astype(np.float32), model.mu)
    x = np.concatenate([states, estimator.actions(joint_actions)], axis=1).astype(np.float32)
    return estimator.predict(th.as_tensor(x, device=model.device))


def local_update(model: Learner, block: int = 0, n_blocks: int = 1) -> None:
    """
    Lines 7–8 of Alg. 1 and 2, batched over the rollout: ``μ̃ = μ + α_μ (mean r^i − μ)`` and SGD steps
    of ``R(s, a; λ)`` towards the agent's own rewards, starting from the consensus point.

    With ``n_blocks > 1`` the team interleaves the fit with mixing rounds: block ``b`` runs a share of the
    rollout's gradient steps, then one round of consensus. That is decentralised gradient descent, whose
    fixed point stays close to the fit of the team reward only while local steps between two mixing
    rounds are few.

    :param block: index of this block in the rollout
    :param n_blocks: number of blocks (the consensus rounds per rollout)
    """
    fit = model._local_fit_data(block, n_blocks)
    if fit is not None:
        assert model.estimator is not None
        model._record_local_fit(model.estimator.fit(*fit))


def local_fit_data(model: Learner, block: int, n_blocks: int) -> tuple[th.Tensor, th.Tensor, int] | None:
    """
    The part of :func:`local_update` before the estimator's gradient steps: the step of ``μ`` and, in the first
    block, the rollout written into the reward replay. It draws no random numbers.

    :param block: index of this block in the rollout
    :param n_blocks: number of blocks
    :return: the fit's inputs, targets and number of samples to draw; None for a learner without an estimator
    """
    buf, estimator = model.rollout_buffer, model.estimator
    rewards = buf.flat("private_rewards")
    if block == 0:
        # Only the Central baselines see the team reward; everyone else tracks its own.
        source = buf.flat("team_rewards") if model.reward_source == "team" else rewards
        if estimator is not None and estimator.config.mu_source == "estimate":
            source = estimator.team_estimate(buf.flat("states"), buf.flat("joint_actions"), model.mu)
        rate = rate_at(model.estimator_config.mu_learning_rate, model._step)
        model.mu = float(track_average(model.mu, float(source.mean()), rate))
        if estimator is not None:
            estimator.fit_data = estimator.remember(model._estimator_inputs(), model._tensor(rewards))
            estimator.set_rate(model._step)
    if estimator is None:
        return None
    assert estimator.fit_data is not None
    inputs, targets = estimator.fit_data
    return inputs, targets, max(1, round(estimator.epochs * len(rewards) / n_blocks))


def record_local_fit(model: Learner, loss: float) -> None:
    """:param loss: the mean squared error of the local fit, logged; the estimator is then checked to be finite"""
    model.logger.record("deco/estimator_loss", loss)
    model.check_finite(model.reward_estimator, "reward estimator", "R(s, a; λ) after its local fit")


def reserve_replay(model: Learner, samples: int) -> None:
    """:param samples: how many more samples this learn() will write into the reward replay"""
    if model.estimator is not None:
        model.estimator.reserve_replay(samples)


def consensus_parts(model: Learner) -> list[th.Tensor]:
    """:return: the parts of its consensus vector, in ``consensus_on`` order (``λ``, ``[μ]``, the critic's weights)"""
    parts = []
    for part in model.consensus_on:
        if part == "estimator":
            assert model.estimator is not None
            parts.append(model.estimator.consensus_vector())
        elif part == "mu":
            parts.append(th.tensor([model.mu], device=model.device))
        else:
            parts.append(nn.utils.parameters_to_vector(model.policy.critic.parameters()).detach().clone())
    return parts


def consensus_vector(model: Learner) -> th.Tensor | None:
    """:return: what this agent sends its neighbours (``consensus_on``, e.g. ``[λ, μ]``); None for nothing"""
    if not model.uses_consensus():
        return None
    return th.cat(model._consensus_parts())


def load_consensus_vector(model: Learner, vector: th.Tensor) -> None:
    """:param vector: the mixed vector, in :func:`consensus_vector` layout"""
    offset = 0
    for part, current in zip(model.consensus_on, model._consensus_parts(), strict=True):
        chunk = vector[offset : offset + current.numel()]
        offset += current.numel()
        if part == "estimator":
            assert model.estimator is not None
            model.estimator.load_consensus_vector(chunk)
        elif part == "mu":
            model.mu = float(chunk[0])
        else:
            with th.no_grad():
                nn.utils.vector_to_parameters(chunk.to(model.device), model.policy.critic.parameters())
