"""The reward-estimator side of a Deco learner: building ``R(s, a; λ)``, its local fit and the consensus vector.

Everything that concerns the team-reward estimator and the average reward ``μ``:

- building the estimator and its optimiser (the shared initial ``λ``, the ``"pooled"`` and ``"features"``
  architectures) and the columns of the joint action it reads (``estimator_neighbours``);
- lines 7–8 of Alg. 1 and 2 of the paper, the local fits ``λ̃^i, μ̃^i``, with the reward replay they draw from;
- the vector each agent sends its neighbours for consensus (line 14), and loading the mixed vector back.

Each function takes the learner first (``model``, not described again below) and is bound in
:class:`~sb3_deco.common.base_algorithm.DecoOnPolicyAlgorithm` as the method of the same name, with a leading
underscore for the private ones (``replay_samples`` is ``_replay_samples``); the functions call each other through
those methods, so that a subclass's override still applies. The state stays on the learner, under the attribute
names that saving, checkpoints and the memory estimate read (``_reward_replay``, ``_estimator_action_dim``, ...).

It is apart from the actor-critic update (:mod:`~sb3_deco.common.agent_update`) because the two meet only
through ``r̂ = R(s, a; λ^i)``, and a reader of either needs none of the other.
"""

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from torch import nn

from sb3_deco.common.linear_features import FeatureTableRegressor
from sb3_deco.common.losses import track_average
from sb3_deco.common.reward_estimators import AgentPooledEstimator, RewardEstimator, fit_regression
from sb3_deco.common.schedules import StepDecay, rate_at
from sb3_deco.common.utils import flat_dim

#: The learner these functions take: a :class:`~sb3_deco.common.base_algorithm.DecoOnPolicyAlgorithm`, whose methods
#: they are. Annotated loosely, because base_algorithm imports this module (a typed import would be a cycle).
Learner = Any

#: Architectures of ``estimator_kwargs["architecture"]``.
ESTIMATOR_ARCHITECTURES = ("mlp", "pooled", "features")
#: What this module keeps on the learner that its saved zip leaves out: the reward replay is training data, not
#: model state (and would weigh megabytes per agent); the estimator's action columns are rebuilt from
#: ``estimator_neighbours`` on load.
UNSAVED_ATTRIBUTES = (
    "_reward_replay",
    "_replay_reserve",
    "_fit_data",
    "_own_columns",
    "_neighbour_columns",
    "_estimator_action_dim",
)


# ------------------------------------------------------------------ building the estimators
def make_estimator(
    model: Learner, input_dim: int, seed: int, joint: bool = False
) -> tuple[RewardEstimator, th.optim.Optimizer]:
    """
    Build a reward estimator and its optimiser from ``estimator_kwargs``.

    :param input_dim: the estimator's input size
    :param seed: seed of its initial parameters (shared by all agents, so that averaging them is meaningful)
    :param joint: whether it is the team-reward estimator ``R(s, a; λ)`` (else an own-action one, ``R(s, a^i; ζ)``)
    :return: the estimator, on the learner's device, and its optimiser
    """
    kwargs = model.estimator_kwargs
    arch, activation = kwargs.get("net_arch", (64, 64)), kwargs.get("activation_fn", nn.ReLU)
    architecture = kwargs.get("architecture", "mlp")
    if architecture not in ESTIMATOR_ARCHITECTURES:
        raise ValueError(f"estimator architecture must be 'mlp', 'pooled' or 'features', got {architecture!r}")
    # A private RNG scope: every agent's λ starts from the same values (one shared seed),
    # without disturbing the global stream that seeds the rest of this agent.
    with th.random.fork_rng(devices=[]):
        th.manual_seed(seed)
        if architecture == "pooled" and joint:
            estimator: RewardEstimator = model._pooled_estimator(arch, activation)
        elif architecture == "features":
            estimator = model._feature_estimator(joint)
        else:
            estimator = RewardEstimator(input_dim, arch, activation)
    if estimator.input_dim != input_dim:
        raise ValueError(f"the {architecture!r} reward estimator reads {estimator.input_dim} inputs, not {input_dim}")
    if model.estimator_step == "nlms":
        estimator.sample_gradient_sq_norm(th.zeros(1, input_dim))  # refuses a model without a closed form
    estimator = estimator.to(model.device)
    optimizer_class = kwargs.get("optimizer_class", th.optim.SGD)
    optimizer = optimizer_class(
        estimator.parameters(), lr=rate_at(model.estimator_learning_rate, 1), **kwargs.get("optimizer_kwargs", {})
    )
    return estimator, optimizer


def pooled_estimator(model: Learner, net_arch: Sequence[int], activation: type[nn.Module]) -> AgentPooledEstimator:
    """
    :param net_arch: hidden sizes
    :param activation: activation class
    :return: an :class:`~sb3_deco.common.reward_estimators.AgentPooledEstimator` over the team
    """
    assert model.joint_action_spaces is not None
    n = len(model.joint_action_spaces)
    action_blocks = {flat_dim(sp) for sp in model.joint_action_spaces}
    if len(action_blocks) != 1 or model.state_dim % n != 0:
        raise ValueError(
            "the 'pooled' estimator needs interchangeable agents: equal action spaces and a global state made "
            f"of {n} equal blocks (got state size {model.state_dim} and action sizes {sorted(action_blocks)})"
        )
    return AgentPooledEstimator(n, model.state_dim // n, action_blocks.pop(), net_arch, activation)


def feature_estimator(model: Learner, joint: bool) -> FeatureTableRegressor:
    """
    A regressor linear on feature tables (paper Sec. 5.1): ``φ(s, a)`` for ``R(s, a; λ)``, ``f^i(s, a^i)`` for
    ``R(s, a^i; ζ)``.

    :param joint: read ``joint_features`` (else this agent's row of ``own_features``)
    :return: the regressor
    """
    key = "joint_features" if joint else "own_features"
    table = model.estimator_kwargs.get(key)
    if table is None or not isinstance(model.action_space, spaces.Discrete):
        raise ValueError(
            f"the 'features' estimator needs Discrete actions and estimator_kwargs[{key!r}]: "
            "(S, A^N, K) joint features, or (N, S, A, L) own-action features"
        )
    table = np.asarray(table)
    if not joint:
        table = table[model.agent_index]
    return FeatureTableRegressor(table, int(model.action_space.n))


def setup_estimators(model: Learner) -> None:
    """
    Build the team-reward estimator ``R(s, a; λ)`` and its optimiser, for learners that use one.
    """
    if model.uses_reward_estimator:
        model._setup_estimator_actions()
        model.reward_estimator, model.estimator_optimizer = model._make_estimator(
            model.state_dim + model._estimator_action_dim, model.estimator_seed, joint=True
        )


def setup_estimator_actions(model: Learner) -> None:
    """
    Set the columns of the joint action that the estimator reads (``estimator_neighbours``): all of them by
    default, else the own action's block and the mean of the neighbours' blocks.
    """
    assert model.joint_action_spaces is not None
    sizes = [flat_dim(sp) for sp in model.joint_action_spaces]
    model._estimator_action_dim = model.joint_action_dim
    model._own_columns = None
    if model.estimator_neighbours is None:
        return
    if model.estimator_kwargs.get("architecture", "mlp") != "mlp":
        raise ValueError("estimator_neighbours needs the 'mlp' estimator (the others read the whole joint action)")
    if len(set(sizes)) != 1:
        raise ValueError(f"estimator_neighbours needs equal action spaces, got action sizes {sizes}")
    bad = [j for j in model.estimator_neighbours if not 0 <= j < len(sizes) or j == model.agent_index]
    if bad:
        raise ValueError(f"estimator_neighbours must be other agents' indices in 0..{len(sizes) - 1}, got {bad}")
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    block = np.arange(sizes[0])
    model._own_columns = offsets[model.agent_index] + block
    model._neighbour_columns = np.stack([offsets[j] + block for j in model.estimator_neighbours] or [block[:0]])
    model._estimator_action_dim = 2 * sizes[0]


# ------------------------------------------------------------------ the estimator's inputs and estimates
def estimator_actions(model: Learner, joint_actions: np.ndarray) -> np.ndarray:
    """
    :param joint_actions: ``(n, joint_action_dim)`` joint actions
    :return: what the estimator reads of them (all of them by default)
    """
    if model._own_columns is None:
        return joint_actions
    own = joint_actions[:, model._own_columns]
    if not model.estimator_neighbours:
        return np.concatenate([own, np.zeros_like(own)], axis=1)
    return np.concatenate([own, joint_actions[:, model._neighbour_columns].mean(axis=1)], axis=1)


def estimator_inputs(model: Learner) -> th.Tensor:
    """
    :return: ``(n_steps * n_envs, input_dim)`` the estimator's inputs ``[s, a]`` on the rollout
    """
    buf = model.rollout_buffer
    return model._tensor(
        np.concatenate([buf.flat("states"), model._estimator_actions(buf.flat("joint_actions"))], axis=1)
    )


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
    with th.no_grad():
        x = np.concatenate([states, model._estimator_actions(joint_actions)], axis=1).astype(np.float32)
        return model.reward_estimator(model._tensor(x)).cpu().numpy()


# ------------------------------------------------------------------ the local fits (lines 7–8)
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
    if fit is None:
        return
    inputs, targets, share = fit
    loss = fit_regression(
        model.reward_estimator,
        model.estimator_optimizer,
        inputs,
        targets,
        share,
        model.estimator_batch_size,
        model.estimator_max_grad_norm,
        normalized=model.estimator_step == "nlms",
    )
    model._record_local_fit(loss)


def local_fit_data(model: Learner, block: int, n_blocks: int) -> tuple[th.Tensor, th.Tensor, int] | None:
    """
    The part of :func:`local_update` before the estimator's gradient steps: the step of ``μ`` and, in the first
    block, the rollout written into the reward replay. It draws no random numbers.

    :param block: index of this block in the rollout
    :param n_blocks: number of blocks
    :return: the fit's inputs, targets and number of samples to draw; None for a learner without an estimator
    """
    buf = model.rollout_buffer
    rewards = buf.flat("private_rewards")
    if block == 0:
        # Only the Central baselines see the team reward; everyone else tracks its own.
        source = buf.flat("team_rewards") if model.reward_source == "team" else rewards
        if model.mu_source == "estimate":
            with th.no_grad():
                source = model.reward_estimator(model._estimator_inputs()).cpu().numpy()
        model.mu = float(track_average(model.mu, float(source.mean()), rate_at(model.mu_learning_rate, model._step)))
        if model.uses_reward_estimator:
            model._fit_data = model._replay_samples(model._estimator_inputs(), model._tensor(rewards))
            model._set_rate(model.estimator_optimizer, model.estimator_learning_rate)
    if not model.uses_reward_estimator:
        return None
    inputs, targets = model._fit_data
    return inputs, targets, max(1, round(model.estimator_epochs * len(rewards) / n_blocks))


def record_local_fit(model: Learner, loss: float) -> None:
    """
    :param loss: the mean squared error of the local fit, logged; the estimator is then checked to be finite
    """
    model.logger.record("deco/estimator_loss", loss)
    model.check_finite(model.reward_estimator, "reward estimator", "R(s, a; λ) after its local fit")


def set_rate(model: Learner, optimizer: th.optim.Optimizer, rate: float | StepDecay) -> None:
    """
    :param optimizer: the optimiser whose learning rate is set
    :param rate: a constant or a ``StepDecay``
    """
    for group in optimizer.param_groups:
        group["lr"] = rate_at(rate, model._step)


def replay_samples(model: Learner, inputs: th.Tensor, targets: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """
    Write the rollout into the reward replay, a ring of ``estimator_buffer_size`` samples (the oldest are
    overwritten; the fit samples uniformly, so order does not matter), and return its filled part.

    The ring's storage grows with use (doubling, up to ``estimator_buffer_size`` rows) instead of being
    allocated whole at the first rollout: a short run holds only what it wrote, and the filled part, hence
    every fit, is the same as with the whole ring allocated up front.

    :param inputs: ``(n, input_dim)`` the rollout's estimator inputs
    :param targets: ``(n,)`` their reward targets
    :return: the replay's filled inputs and targets (the rollout's own when the replay is off)
    """
    capacity = model.estimator_buffer_size
    if capacity <= 0:
        return inputs, targets
    replay = getattr(model, "_reward_replay", None)
    if replay is None:
        replay = {"inputs": inputs[:0].clone(), "targets": targets[:0].clone(), "pos": 0, "size": 0}
        model._reward_replay = replay
    n = min(len(inputs), capacity)
    needed = min(capacity, replay["size"] + n)
    if len(replay["inputs"]) < needed:
        # Sized for the rest of the budget where the team said it (reserve_replay), else doubled.
        reserved = getattr(model, "_replay_reserve", 0)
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


def reserve_replay(model: Learner, samples: int) -> None:
    """
    :param samples: how many more samples this learn() will write into the reward replay: its storage grows
        once to hold them (up to ``estimator_buffer_size``), instead of doubling as it fills
    """
    replay = getattr(model, "_reward_replay", None)
    size = 0 if replay is None else int(replay["size"])
    model._replay_reserve = min(model.estimator_buffer_size, size + int(samples))


# ------------------------------------------------------------------ consensus (line 14)
def consensus_parts(model: Learner) -> list[th.Tensor]:
    """
    :return: the parts of its consensus vector, in ``consensus_on`` order (``λ``, ``[μ]``, the critic's weights)
    """
    parts = []
    for part in model.consensus_on:
        if part == "estimator":
            parts.append(model.reward_estimator.parameters_vector())
        elif part == "mu":
            parts.append(th.tensor([model.mu], device=model.device))
        else:
            parts.append(nn.utils.parameters_to_vector(model.policy.critic.parameters()).detach().clone())
    return parts


def consensus_vector(model: Learner) -> th.Tensor | None:
    """
    :return: what this agent sends its neighbours (``consensus_on``, e.g. ``[λ, μ]``); None for nothing
    """
    if not model.uses_consensus():
        return None
    return th.cat(model._consensus_parts())


def load_consensus_vector(model: Learner, vector: th.Tensor) -> None:
    """
    :param vector: the mixed vector, in :func:`consensus_vector` layout
    """
    offset = 0
    for part, current in zip(model.consensus_on, model._consensus_parts(), strict=True):
        chunk = vector[offset : offset + current.numel()]
        offset += current.numel()
        if part == "estimator":
            model.reward_estimator.load_parameters_vector(chunk)
        elif part == "mu":
            model.mu = float(chunk[0])
        else:
            with th.no_grad():
                nn.utils.vector_to_parameters(chunk.to(model.device), model.policy.critic.parameters())
