"""What a team's learners hold in memory, estimated before it is allocated, and giving it back.

:func:`check_team_memory` is ``DecoTeam(memory_limit=...)``'s guard. It counts, per learner, what the learner
allocates and keeps (:class:`MemoryEstimate`): the networks with their gradients and Adam's two moments, the
rollout buffer as it is resident (image observations in their uint8 dtype; the terminal observations only where an
episode is truncated), the reward replay; and, once for the team, the working memory of the largest learner's
update (one minibatch's activations and their gradients; the learners update one after the other). It does not
count what a Python process holds without a team: the interpreter, the imported libraries, the code torch loads
on its first convolution or backward pass (about 0.15 GiB on Linux) and the env copies. On 20-piston pistonball and
on a Box MLP team it is within 20 % of the peak resident memory a team adds to a process that imported
everything and built its env (``tests/test_memory.py``).

:func:`release_memory` collects unreachable teams (their learners refer to each other in cycles, which only the
garbage collector frees) and hands freed heap memory back to the system, which glibc otherwise keeps.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import get_flattened_obs_dim
from stable_baselines3.common.torch_layers import FlattenExtractor
from torch import nn

from sb3_deco.common.agent.policies import DecoPolicy
from sb3_deco.common.estimation.columns import estimator_columns
from sb3_deco.common.utils import flat_dim

#: A gibibyte, the unit of the team's memory bound (``DecoTeam(memory_limit=...)``).
GIB = 1024**3
#: Bytes held per parameter: its value, its gradient and Adam's two moments.
BYTES_PER_PARAMETER = 16


def mlp_parameter_count(sizes: list[int]) -> int:
    """:return: the parameters of fully connected layers of the given sizes (input first), with biases"""
    return sum(a * b + b for a, b in zip(sizes[:-1], sizes[1:], strict=False))


class PolicyFootprint(NamedTuple):
    """The size of a policy, and the floats one sample's pass through it holds (:func:`policy_footprint`)."""

    #: parameters of the actor, the critic and the features extractor
    parameters: int
    #: the actor's and the critic's float inputs
    inputs: int
    #: every layer's output (what autograd keeps for the backward pass)
    outputs: int
    #: the largest layer's output (with its input, or its gradient, what a pass holds at its peak besides)
    largest: int
    #: whether it is the MLP policy, whose agents a team updates stacked (:mod:`~sb3_deco.common.agent.stacked_update`)
    stackable: bool = False

    @property
    def training_floats(self) -> int:
        """:return: the floats one sample's forward and backward pass holds at its peak: the input and its float
        conversion, every layer's output, and the largest layer's output gradient and input gradient"""
        return 2 * self.inputs + self.outputs + 2 * self.largest

    @property
    def inference_floats(self) -> int:
        """:return: the floats one sample's pass without gradients holds at its peak"""
        return self.inputs + 2 * self.largest


def policy_footprint(
    policy_class: type[DecoPolicy],
    observation_space: spaces.Space,
    action_space: spaces.Space,
    critic_input_dim: int,
    critic_output_dim: int,
    policy_kwargs: dict[str, Any] | None = None,
) -> PolicyFootprint:
    """
    The size of a policy and of one sample's pass through it, before it is built. The MLP policy is counted from
    its layer sizes; any other (CNNs, custom extractors) is built on torch's ``meta`` device, which allocates
    nothing, and one meta sample is passed through it.

    :param policy_class: the policy class
    :param observation_space: the agent's (encoded) observation space
    :param action_space: its action space
    :param critic_input_dim: size of the critic's input
    :param critic_output_dim: number of critic outputs
    :param policy_kwargs: the policy's keyword arguments
    :return: the parameters and the floats of one sample's pass
    """
    kwargs = dict(policy_kwargs or {})
    extractor = kwargs.get("features_extractor_class", FlattenExtractor)
    if policy_class is DecoPolicy and extractor is FlattenExtractor:
        arch = kwargs.get("net_arch") or dict(pi=[64, 64], vf=[64, 64])
        pi, vf = (arch["pi"], arch["vf"]) if isinstance(arch, dict) else (arch, arch)
        features = get_flattened_obs_dim(observation_space)
        latent = pi[-1] if pi else features
        if isinstance(action_space, spaces.Box):
            outputs = 2 * int(np.prod(action_space.shape))
            head = latent * outputs + outputs  # Beta's two layers; a bound on the Gaussian's mean layer and log-std
        else:
            outputs = flat_action_size(action_space)
            head = mlp_parameter_count([latent, outputs])
        critic = [int(critic_input_dim), *vf, int(critic_output_dim)]
        layers = [*pi, *pi, outputs, *vf, *vf, int(critic_output_dim)]  # each hidden layer's output and activation
        parameters = mlp_parameter_count([features, *pi]) + head + mlp_parameter_count(critic)
        return PolicyFootprint(parameters, features + int(critic_input_dim), sum(layers), max(layers), True)
    with th.device("meta"):
        policy = policy_class(
            observation_space,
            action_space,
            lambda _: 0.0,
            critic_input_dim=critic_input_dim,
            critic_output_dim=critic_output_dim,
            **kwargs,
        )
        return _pass_footprint(policy)


def _pass_footprint(policy: DecoPolicy) -> PolicyFootprint:
    """:return: ``policy``'s footprint, its layers' outputs recorded on one sample (``policy`` on ``meta``)"""
    sizes: list[int] = []
    leaves = [m for m in policy.modules() if not list(m.children()) and not isinstance(m, nn.Flatten)]
    hooks = [m.register_forward_hook(lambda _m, _i, out: sizes.append(out.numel())) for m in leaves]
    obs_shape = policy.observation_space.shape
    try:
        if isinstance(policy.observation_space, spaces.Box) and obs_shape:
            latent = policy.actor_net(policy.extract_features(th.zeros(1, *obs_shape), policy.features_extractor))
            policy.action_net(latent)
        policy.critic_values(th.zeros(1, policy.critic_input_dim))
    finally:
        for hook in hooks:
            hook.remove()
    parameters = sum(p.numel() for p in policy.parameters())
    inputs = int(np.prod(obs_shape or (1,))) + policy.critic_input_dim
    return PolicyFootprint(parameters, inputs, sum(sizes), max(sizes, default=0))


def flat_action_size(space: spaces.Space) -> int:
    """:return: the number of logits (Discrete, MultiDiscrete) or outputs (MultiBinary) of an action head"""
    if isinstance(space, spaces.Discrete):
        return int(space.n)
    if isinstance(space, spaces.MultiDiscrete):
        return int(np.sum(space.nvec))
    return int(np.prod(space.shape or (1,)))


@dataclass
class MemoryEstimate:
    """What an agent's learner holds, in bytes (the team's memory check, :func:`check_memory`)."""

    #: parameters of the policy and the reward estimators, with their gradients and optimiser moments
    networks: int = 0
    #: the rollout buffer as it is resident, with the copies its training keeps
    rollout: int = 0
    #: the reward replay (``EstimatorConfig.buffer_size`` rows at most)
    replay: int = 0
    #: what its update holds while it runs and then frees: one minibatch's activations and their gradients, or the
    #: pass without gradients over the whole rollout at its end, whichever is larger
    working: int = 0
    #: its part of a stacked update's working memory (0 where it is not stacked): its rollout as tensors, copied
    #: into the stacked block, and its minibatch's activations
    stacked: int = 0

    @property
    def total(self) -> int:
        """:return: what the learner keeps between its updates (``working`` apart)"""
        return self.networks + self.rollout + self.replay


def rollout_buffer_bytes(
    n_steps: int,
    n_envs: int,
    observation_space: spaces.Space,
    action_space: spaces.Space,
    state_dim: int,
    joint_action_dim: int,
) -> int:
    """
    :return: the resident bytes of a :class:`~sb3_deco.common.agent.buffers.DecoRolloutBuffer`: the observations in
        their
        dtype (training's flattened copy replaces them); the states and joint actions, with the flattened copy that
        training keeps of them (none for one env copy, where flattening is a view) and the estimator's float input;
        the actions and the scalar fields; the terminal observation, state and joint action of one truncated episode
        per env copy (their storage becomes resident only where written)
    """
    rows, n_envs = int(n_steps) * int(n_envs), int(n_envs)
    obs = int(np.prod(observation_space.shape or (1,))) * np.dtype(observation_space.dtype or np.float32).itemsize
    actions = int(np.prod(action_space.shape or (1,))) * 8
    inputs = 4 * (int(state_dim) + int(joint_action_dim))
    copies = 3 if n_envs > 1 else 2
    return rows * (obs + copies * inputs + actions + 12 * 4) + n_envs * (obs + inputs)


def stacked_bytes(model: Any, footprint: PolicyFootprint) -> int:
    """
    :param model: a learner, built or not
    :param footprint: its policy's footprint
    :return: what it adds to a stacked update while it runs (0 for a policy that is not stacked): its whole
        rollout as tensors (observations, actions, states, joint actions, the scalars), the observations, actions
        and the critic's input without the own action copied again into the stacked block, and its minibatch's pass
    """
    if not footprint.stackable:
        return 0
    rows = int(model.n_steps) * int(model.n_envs)
    own = flat_dim(model.action_space)
    critic = model._critic_input_dim() - (own if model._q_takes_action and not model.joint_critic else 0)
    fields = 2 * (get_flattened_obs_dim(model.observation_space) + own) + critic + model.state_dim
    fields += model.joint_action_dim + 8
    return 4 * (rows * fields + min(int(model.batch_size), rows) * footprint.training_floats)


def working_bytes(model: Any, footprint: PolicyFootprint) -> int:
    """
    :param model: a learner, built or not
    :param footprint: its policy's footprint
    :return: the most its update holds at once, and frees: a minibatch's forward and backward pass, or the pass
        without gradients over the rollout that its end makes (Q-Deco's counterfactual baseline)
    """
    rows = int(model.n_steps) * int(model.n_envs)
    batch = min(int(model.batch_size), rows)
    return 4 * max(batch * footprint.training_floats, rows * footprint.inference_floats)


def replay_bytes(rows: int, input_dim: int) -> int:
    """:return: the bytes of a reward replay of ``rows`` float32 ``(input, target)`` samples"""
    return int(rows) * 4 * (int(input_dim) + 1)


def replay_rows(model: Any, samples: int = 0) -> int:
    """:return: the rows of a learner's reward replay once ``samples`` more are written (0 without a replay)"""
    buffer_size = model.estimator_config.buffer_size
    if not model.uses_reward_estimator or buffer_size <= 0:
        return 0
    estimator = getattr(model, "estimator", None)
    size = 0 if estimator is None or estimator.replay is None else int(estimator.replay["size"])
    return min(buffer_size, size + int(samples))


def learner_memory(model: Any, rows: int = 0) -> MemoryEstimate:
    """
    The bytes a learner holds, also before its networks and buffers are built (``_init_setup_model=False``).

    :param model: a :class:`~sb3_deco.common.agent.base_algorithm.DecoOnPolicyAlgorithm`
    :param rows: rows of the reward replay to count
    :return: networks (with gradients and optimiser moments), rollout buffer, replay and the update's working memory
    """
    config = model.estimator_config
    estimator_input = model.state_dim + estimator_columns(config, model.joint_action_spaces, model.agent_index)[2]
    footprint = policy_footprint(
        model.policy_class,
        model.observation_space,
        model.action_space,
        model._critic_input_dim(),
        model._critic_output_dim(),
        model.policy_kwargs,
    )
    policy = getattr(model, "policy", None)
    if policy is not None:
        modules = [policy, getattr(model, "reward_estimator", None), getattr(model, "truncated_estimator", None)]
        params = sum(p.numel() for m in modules if m is not None for p in m.parameters())
    else:
        arch = list(config.net_arch)
        params = footprint.parameters
        if model.uses_reward_estimator:
            params += mlp_parameter_count([estimator_input, *arch, 1])
        if getattr(model, "uses_truncated_estimator", False):
            params += mlp_parameter_count([model.state_dim + flat_dim(model.action_space), *arch, 1])
    rollout = rollout_buffer_bytes(
        model.n_steps,
        model.n_envs,
        model.observation_space,
        model.action_space,
        model.state_dim,
        model.joint_action_dim,
    )
    replay = replay_bytes(rows, estimator_input)
    working = working_bytes(model, footprint)
    return MemoryEstimate(BYTES_PER_PARAMETER * params, rollout, replay, working, stacked_bytes(model, footprint))


def team_memory(estimates: Sequence[MemoryEstimate]) -> int:
    """
    :param estimates: one per learner
    :return: the bytes the team's learners hold at their peak: what each keeps, and the working memory of the
        largest update (one learner's, as they update one after the other, or a stacked update's, for them all)
    """
    working = max([0, sum(e.stacked for e in estimates), *(e.working for e in estimates)])
    return sum(e.total for e in estimates) + working


def planned_memory(models: Sequence[Any], samples: int = 0) -> list[MemoryEstimate]:
    """
    :param models: the learners, built or not
    :param samples: samples each will write into its reward replay
    :return: what each will hold (:func:`team_memory` sums them as the guard does)
    """
    return [learner_memory(m, replay_rows(m, samples)) for m in models]


def check_team_memory(models: Sequence[Any], samples: int, limit_gib: float | None, state_of: str | None) -> int:
    """
    Refuse learners that would hold more than ``limit_gib``, before they allocate it.

    :param models: the learners, built or not
    :param samples: samples each will write into its reward replay
    :param limit_gib: the bound in GiB (``DecoTeam(memory_limit=...)``); None checks nothing
    :param state_of: the env's name where the global state is its own ``state()``, else None
    :return: the bytes they will hold (:func:`team_memory`)
    :raises MemoryError: naming the parts, the settings behind them and ``memory_limit``
    """
    estimates = planned_memory(models, samples)
    if limit_gib is None:
        return team_memory(estimates)
    first = models[0]
    params = max(e.networks for e in estimates) // BYTES_PER_PARAMETER
    replay = (
        f"EstimatorConfig.buffer_size={first.estimator_config.buffer_size} samples of {first.state_dim} state floats "
        "plus the joint action"
    )
    if state_of is not None:
        replay += (
            f"; the state is {state_of}'s state(): set state_is_concat_obs = True on the env (env.unwrapped) to use "
            "the observations"
        )
    knobs = {
        "replay": replay,
        "networks": f"{params / 1e6:.1f}M parameters in the largest learner; a CNN's features_dim sets most of them: "
        "policy_kwargs={'features_extractor_kwargs': {'features_dim': 64}}",
        "rollout": f"n_steps={first.n_steps} x {first.n_envs} env copies of observations and states",
        "working": f"one update's activations: batch_size={first.batch_size} samples, or the whole rollout",
    }
    check_memory(estimates, limit_gib, knobs)
    return team_memory(estimates)


def check_memory(estimates: Sequence[MemoryEstimate], limit_gib: float | None, knobs: dict[str, str]) -> None:
    """
    Refuse a team whose learners would hold more than ``limit_gib``, before it allocates it.

    :param estimates: one per learner
    :param limit_gib: the bound in GiB; None checks nothing
    :param knobs: the settings behind each part (``"replay"``, ``"networks"``, ``"rollout"``, ``"working"``), said in
        the message
    :raises MemoryError: naming the parts, their settings and ``memory_limit``
    """
    if limit_gib is None:
        return
    total = team_memory(estimates)
    if total <= limit_gib * GIB:
        return
    parts = {
        "replay": sum(e.replay for e in estimates),
        "networks": sum(e.networks for e in estimates),
        "rollout": sum(e.rollout for e in estimates),
        "working": team_memory(estimates) - sum(e.total for e in estimates),
    }
    said = "; ".join(
        f"{name} {size / GIB:.2f} GiB ({knobs[name]})"
        for name, size in sorted(parts.items(), key=lambda item: -item[1])
        if size
    )
    raise MemoryError(
        f"the team's {len(estimates)} learners would hold about {total / GIB:.2f} GiB, above memory_limit="
        f"{limit_gib:g} GiB: {said}. Lower those settings, or raise memory_limit (DecoTeam(memory_limit=...); None "
        "checks nothing)"
    )


def _malloc_trim() -> Any:
    """:return: glibc's ``malloc_trim``, or None where the C library has none (macOS, musl)"""
    name = ctypes.util.find_library("c")
    try:
        return getattr(ctypes.CDLL(name), "malloc_trim", None) if name else None
    except OSError:
        return None


_MALLOC_TRIM = _malloc_trim()


def release_heap() -> None:
    """Hand the heap memory glibc holds freed back to the system (``malloc_trim``; nothing elsewhere)."""
    if _MALLOC_TRIM is not None:
        _MALLOC_TRIM(0)


def release_memory() -> None:
    """
    Free unreachable teams and hand freed memory back to the system: a team's learners, buffers and env refer to
    one another in cycles, which only the garbage collector frees, and glibc keeps freed heap memory for reuse
    (``malloc_trim`` returns it). Called before a team builds its learners and when one is closed.
    """
    gc.collect()
    release_heap()
