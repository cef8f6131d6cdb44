"""One actor-critic update for all of a team's alike agents at once.

A team of N agents runs N small updates per minibatch: N forward passes, N backward passes and N optimiser
steps, each dominated by per-call overhead for these small networks. Where the agents are alike (same
algorithm, same MLP architecture, same update settings) :func:`train_stacked` stacks their parameters along a
leading agent dimension and runs the loop of the per-agent update
(:func:`~sb3_deco.common.agent.update_loop.run_update`) once for all, on :class:`StackedMinibatches`, which gives per
minibatch:

- one batched matrix product per layer (``baddbmm`` over the agent dimension),
- one backward pass of the summed losses (the agents' parameters are disjoint, so each receives the gradient of
  its own loss),
- each agent's own gradient-norm clip, and one optimiser step over the stacked tensors.

Discrete actions and bounded Box actions (the squashed Gaussian, the Beta and the clipped Gaussian of
:mod:`sb3_deco.common.agent.distributions`) are covered. Random draws are taken agent after agent, in the order and
with the shapes of the agents' own calls, so the random streams advance as they would agent by agent: the
squashed Gaussian's entropy draws its noise before the update, one tensor per agent and minibatch.

The agents stay separate SB3 learners: their parameters and optimiser states are stacked at the start of the
update and written back at its end (an agent's at its KL early stop, ``target_kl``, if one comes), so ``save``,
``load``, callbacks and loggers see them as before. Each agent's minibatch order is drawn from its random stream as
its own ``train()`` draws it, every epoch's in advance: after an early stop the streams are past epochs not run.

Per agent the same operations run in the same order, except that each layer's matrix product is one batched
product over the agents. A batched product and ``F.linear`` on separately allocated tensors may choose different
BLAS kernels (by size, memory alignment and CPU), whose float32 sums round differently, so the result equals the
per-agent ``train()`` to rounding, not bit for bit: within a relative ``1e-5`` after a few updates
(``tests/test_stacked_update.py`` measures it). Over a long run such differences grow as any change of rounding
does, so a stacked and a per-agent run of the same seed end at statistically alike, not equal, policies. Teams
that do not qualify (:func:`stacking_obstacle` says why) train per agent.

:class:`StackedActors` does the same for acting: one forward pass of all actors per joint step, and one
``multinomial`` draw over all agents' rows, which takes the same numbers from the global stream in the same
order as the agents' own draws one after the other.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import FlattenExtractor
from torch import nn

from sb3_deco.common.agent.base_algorithm import DecoOnPolicyAlgorithm
from sb3_deco.common.agent.distributions import (
    BetaDistribution,
    BoundedDistribution,
    ClippedGaussianDistribution,
    SquashedGaussianDistribution,
    _DiagGaussian,
)
from sb3_deco.common.agent.policies import DecoPolicy, categorical_log_prob_entropy, sample_categorical
from sb3_deco.common.agent.update_loop import ForwardPass, current_clip_range, run_update

if TYPE_CHECKING:
    from sb3_deco.common.agent.learner import Learner

#: The Box distributions whose stacked evaluation is covered (exact classes, not subclasses).
BOX_DISTRIBUTIONS = (SquashedGaussianDistribution, BetaDistribution, ClippedGaussianDistribution)

#: Optimisers whose step is elementwise, so that one step over stacked tensors is each agent's own step.
ELEMENTWISE_OPTIMIZERS = (th.optim.Adam, th.optim.AdamW, th.optim.SGD, th.optim.RMSprop, th.optim.Adagrad)
#: Settings of ``train()`` that must be equal across the agents.
UPDATE_SETTINGS = (
    "n_epochs",
    "batch_size",
    "n_steps",
    "n_envs",
    "normalize_advantage",
    "ent_coef",
    "vf_coef",
    "max_grad_norm",
    "target_kl",
    "critic_kind",
    "joint_critic",
    "critic_input",
)
_UPDATE_METHODS: dict[type, tuple[str, ...]] = {
    DecoOnPolicyAlgorithm: ("train", "q_values", "_critic_batch_input", "encode_own_actions"),
    DecoPolicy: ("evaluate_actions", "critic_values", "extract_features", "get_distribution", "env_action"),
}
_ACTING_METHODS: dict[type, tuple[str, ...]] = {
    DecoOnPolicyAlgorithm: ("act",),
    DecoPolicy: ("forward", "extract_features", "get_distribution"),
}


def _is_mlp(module: nn.Module) -> bool:
    """:return: whether ``module`` is a ``Sequential`` of ``Linear`` layers and parameter-free modules"""
    return isinstance(module, nn.Sequential) and all(
        isinstance(layer, nn.Linear) or not any(True for _ in layer.parameters()) for layer in module
    )


def _optimizer_options(optimizer: th.optim.Optimizer) -> list[dict[str, Any]]:
    return [{k: v for k, v in group.items() if k != "params"} for group in optimizer.param_groups]


def _network_obstacle(models: Sequence[Learner]) -> str | None:
    """:return: why the agents' actors cannot be stacked (None if they can)"""
    if len(models) < 2:
        return "a single learner"
    first = models[0]
    for model in models:
        policy = model.policy
        if type(model) is not type(first) or type(policy) is not type(first.policy):
            return "agents of different classes"
        obstacle = _action_obstacle(model, first)
        if obstacle is not None:
            return obstacle
        if not isinstance(policy.features_extractor, FlattenExtractor):
            return f"the features extractor {type(policy.features_extractor).__name__} (stacked updates need MLPs)"
        if not (_is_mlp(policy.actor_net) and _is_mlp(policy.critic) and isinstance(policy.action_net, nn.Linear)):
            return "networks other than MLPs"
        if model.device != first.device:
            return "agents on different devices"
        if [p.shape for p in _parameters(model)] != [p.shape for p in _parameters(first)]:
            return "networks of different shapes"
    return None


def _action_obstacle(model: Learner, first: Learner) -> str | None:
    """:return: why ``model``'s actions cannot be stacked with ``first``'s (None if they can)"""
    dist, reference = model.policy.action_dist, first.policy.action_dist
    if type(model.policy).get_distribution is not DecoPolicy.get_distribution:
        return f"{type(model.policy).__name__} has its own get_distribution()"
    if isinstance(model.action_space, spaces.Discrete) and model.policy._fast_categorical():
        return None
    if not (isinstance(model.action_space, spaces.Box) and type(dist) in BOX_DISTRIBUTIONS):
        return f"{model.action_space} actions (stacked updates cover Discrete and bounded Box actions)"
    if type(dist) is not type(reference):
        return "different action distributions"
    assert isinstance(dist, BoundedDistribution) and isinstance(reference, BoundedDistribution)
    if not (th.equal(dist.low, reference.low) and th.equal(dist.high, reference.high)):
        return "different action bounds"
    return None


def _own_method_obstacle(models: Sequence[Learner], methods: dict[type, tuple[str, ...]]) -> str | None:
    for owner, names in methods.items():
        for model in models:
            obj = model if owner is DecoOnPolicyAlgorithm else model.policy
            for name in names:
                if getattr(type(obj), name) is not getattr(owner, name):
                    return f"{type(obj).__name__} has its own {name}()"
    return None


def stacking_obstacle(models: Sequence[Learner]) -> str | None:
    """
    :param models: a team's learners, after their learning rates are set for this update
    :return: why their update cannot be stacked (None if it can): the first difference found
    """
    first = models[0]
    obstacle = _network_obstacle(models) or _own_method_obstacle(models, _UPDATE_METHODS)
    if obstacle is not None:
        return obstacle
    if not all(m.trains_critic for m in models):
        return "a shared critic (trained by one agent only)"
    if any(m.critic_epochs for m in models):
        return "critic-only epochs (critic_epochs > 0)"
    for model in models:
        for name in UPDATE_SETTINGS:
            if getattr(model, name) != getattr(first, name):
                return f"different {name}"
        if current_clip_range(model) != current_clip_range(first):
            return "different clip_range"
        optimizer = model.policy.optimizer
        if type(optimizer) is not type(first.policy.optimizer) or not isinstance(optimizer, ELEMENTWISE_OPTIMIZERS):
            return f"the optimiser {type(optimizer).__name__} (stacked updates need an elementwise one)"
        if _optimizer_options(optimizer) != _optimizer_options(first.policy.optimizer):
            return "different optimiser settings or learning rates"
        if not _scalar_states_equal(optimizer, first.policy.optimizer):
            return "optimiser states at different steps"
    return None


def acting_obstacle(models: Sequence[Learner]) -> str | None:
    """:return: why the agents cannot act in one stacked pass (None if they can)"""
    obstacle = _network_obstacle(models) or _own_method_obstacle(models, _ACTING_METHODS)
    if obstacle is None and any(m.random_state is not None for m in models):
        return "each agent draws from its own random streams"
    return obstacle


def _parameters(model: Learner) -> list[th.Tensor]:
    return [p for group in model.policy.optimizer.param_groups for p in group["params"]]


def _scalar_states_equal(optimizer: th.optim.Optimizer, reference: th.optim.Optimizer) -> bool:
    """Whether the non-stacked parts of the states (Adam's ``step``) agree, and both have state or neither."""
    for group, ref_group in zip(optimizer.param_groups, reference.param_groups, strict=True):
        for p, q in zip(group["params"], ref_group["params"], strict=True):
            state, ref = optimizer.state.get(p, {}), reference.state.get(q, {})
            if state.keys() != ref.keys():
                return False
            for key, value in state.items():
                if _per_element(value, p.shape):
                    continue
                if isinstance(value, th.Tensor) != isinstance(ref[key], th.Tensor):
                    return False
                if isinstance(value, th.Tensor) and not th.equal(value, ref[key]):
                    return False
                if not isinstance(value, th.Tensor) and value != ref[key]:
                    return False
    return True


def _per_element(value: Any, shape: th.Size) -> bool:
    """:return: whether an optimiser-state entry holds one value per parameter element (Adam's moments)"""
    return isinstance(value, th.Tensor) and value.shape == shape


def _copy(value: Any) -> Any:
    return value.clone() if isinstance(value, th.Tensor) else value


class _Stack:
    """Agents' parameters stacked along a leading agent dimension, run through agent 0's network structure."""

    #: agent 0's parameter -> the agents' parameters stacked, ``(N, *shape)``
    stacked: dict[th.Tensor, th.Tensor]

    def linear(self, layer: nn.Linear, x: th.Tensor) -> th.Tensor:
        """:return: each agent's ``layer`` on its ``x[i]``"""
        return _linear(x, self.stacked[layer.weight], None if layer.bias is None else self.stacked[layer.bias])

    def mlp(self, sequential: nn.Sequential, x: th.Tensor) -> th.Tensor:
        for layer in sequential:
            x = self.linear(layer, x) if isinstance(layer, nn.Linear) else layer(x)
        return x

    def action_params(self, policy: DecoPolicy, obs: th.Tensor) -> th.Tensor:
        """
        :param obs: ``(N, B, *obs_shape)`` each agent's observations
        :return: ``(N, B, out)`` each agent's action head: logits (Discrete), the Gaussian's mean or the Beta's
            concentration pre-activations (Box)
        """
        n_agents, size = obs.shape[:2]
        features = policy.extract_features(obs.reshape(n_agents * size, *obs.shape[2:]), policy.features_extractor)
        latent = self.mlp(policy.actor_net, features.reshape(n_agents, size, -1))  # type: ignore[arg-type]
        return self.linear(policy.action_net, latent)  # type: ignore[arg-type]

    def box_distribution(
        self, policy: DecoPolicy, dist: BoundedDistribution, params: th.Tensor, agent: int | None = None
    ) -> BoundedDistribution:
        """
        :param dist: a copy of agent 0's distribution object, set to the parameters given
        :param params: ``(N, B, out)`` :meth:`action_params`
        :param agent: set one agent's distribution (``params[agent]``) instead of all agents' at once
        :return: ``dist``, as ``policy.get_distribution`` sets it
        """
        rows = slice(None) if agent is None else agent
        if policy.log_std is None:
            return dist.proba_distribution(params[rows])  # type: ignore[call-arg]
        log_std = self.stacked[policy.log_std]
        return dist.proba_distribution(  # type: ignore[call-arg]
            params[rows], log_std.unsqueeze(1) if agent is None else log_std[agent]
        )


def _normalised(logits: th.Tensor) -> th.Tensor:
    """:return: logits normalised by their log-sum-exp, as :meth:`DecoPolicy._categorical_logits` gives them"""
    return logits - logits.logsumexp(dim=-1, keepdim=True)


class _StackedParameters(_Stack):
    """
    Parameters and optimiser states of several alike networks, stacked for one update (leaves that replace them
    during it): the agents' policies, or their reward estimators.

    :param optimizers: each agent's optimiser, over its parameters (alike groups, options and states)
    """

    def __init__(self, optimizers: list[th.optim.Optimizer]):
        self.optimizers = optimizers
        self.per_agent = [[p for group in o.param_groups for p in group["params"]] for o in optimizers]
        self.stacked = {
            p0: th.stack([params[k].detach() for params in self.per_agent]).requires_grad_()
            for k, p0 in enumerate(self.per_agent[0])
        }
        reference = optimizers[0]
        groups = [
            {**options, "params": [self.stacked[p] for p in group["params"]]}
            for options, group in zip(_optimizer_options(reference), reference.param_groups, strict=True)
        ]
        if isinstance(reference, (th.optim.Adam, th.optim.AdamW)) and not reference.defaults.get("fused"):
            # Adam's multi-tensor step: the per-tensor loop's elementwise arithmetic, in fewer calls.
            for group in groups:
                group["foreach"] = True
        self.optimizer = type(reference)(groups, **reference.defaults)
        self.written: set[int] = set()  # the agents written back (write_back)
        for k, p0 in enumerate(self.per_agent[0]):
            states = [o.state.get(params[k], {}) for o, params in zip(optimizers, self.per_agent, strict=True)]
            if states[0]:
                self.optimizer.state[self.stacked[p0]] = {
                    key: th.stack([s[key] for s in states]) if _per_element(value, p0.shape) else _copy(value)
                    for key, value in states[0].items()
                }

    def clip_gradients(self, max_norm: float) -> None:
        """Each agent's ``clip_grad_norm_`` over its own parameters, with torch's own norm and scaling."""
        grads = [leaf.grad for leaf in self.stacked.values() if leaf.grad is not None]
        # Each tensor's norm per agent, then the norm of those: clip_grad_norm_'s two stages.
        per_tensor = th.stack([th.linalg.vector_norm(g.flatten(1), dim=1) for g in grads])
        norms = th.linalg.vector_norm(per_tensor, dim=0)
        coef = th.clamp(float(max_norm) / (norms + 1e-6), max=1.0)
        for g in grads:
            g.mul_(coef.view(-1, *([1] * (g.dim() - 1))))

    def write_back(self, agents: Sequence[int] | None = None) -> None:
        """Copy the stacked parameters and optimiser state back into the agents' own tensors, once per agent: into
        ``agents`` (that stop early, while the stack goes on moving their rows), or all that are not yet."""
        todo = [i for i in (range(len(self.optimizers)) if agents is None else agents) if i not in self.written]
        self.written.update(todo)
        with th.no_grad():
            for k, p0 in enumerate(self.per_agent[0]):
                leaf = self.stacked[p0]
                state = self.optimizer.state.get(leaf, {})
                for i in todo:
                    self.per_agent[i][k].copy_(leaf[i])
                    if state:
                        self.optimizers[i].state[self.per_agent[i][k]] = {
                            key: value[i].clone() if _per_element(value, leaf.shape) else _copy(value)
                            for key, value in state.items()
                        }


def _linear(x: th.Tensor, weight: th.Tensor, bias: th.Tensor | None) -> th.Tensor:
    """:return: ``F.linear`` of each agent's ``x[i]`` with its ``weight[i]`` and ``bias[i]``, ``(N, B, out)``"""
    if bias is None:
        return th.bmm(x, weight.transpose(1, 2))
    return th.baddbmm(bias.unsqueeze(1), x, weight.transpose(1, 2))


class StackedActors(_Stack):
    """
    The agents' actors stacked for one rollout, during which their parameters do not change: one forward pass and
    one draw per joint step (:meth:`DecoOnPolicyAlgorithm.act` for all agents). Check :func:`acting_obstacle`
    first.

    :param models: alike learners that draw from the global streams
    """

    def __init__(self, models: Sequence[Learner]):
        self.policy = models[0].policy
        self.dist = copy.copy(self.policy.action_dist)
        per_agent = [m.policy.actor_parameters() for m in models]
        self.stacked = {p0: th.stack([params[k].detach() for params in per_agent]) for k, p0 in enumerate(per_agent[0])}

    def act(self, obs: list[np.ndarray]) -> list[tuple[np.ndarray, th.Tensor]]:
        """
        :param obs: each agent's ``(n_envs, *obs_shape)`` observations, as its networks read them
        :return: each agent's actions and log-probabilities, as its own :meth:`~DecoOnPolicyAlgorithm.act` gives them
        """
        policy = self.policy
        with th.no_grad():
            params = self.action_params(policy, th.as_tensor(np.stack(obs), device=policy.device))
            if isinstance(self.dist, BoundedDistribution):
                if type(self.dist).sample is _DiagGaussian.sample:
                    # Each agent's standard-normal noise, drawn in agent order as its own rsample() draws it,
                    # then rsample()'s own elementwise loc + noise * scale for all agents at once.
                    noise = th.stack([th.empty(params.shape[1:], device=params.device).normal_() for _ in obs])
                    box = self.box_distribution(policy, self.dist, params)
                    gaussian = box.distribution
                    assert isinstance(gaussian, th.distributions.Normal)
                    actions = gaussian.loc + noise * gaussian.scale
                else:
                    # One draw per agent, in agent order, as each agent's own forward() draws it.
                    actions = th.stack(
                        [self.box_distribution(policy, self.dist, params, i).sample() for i in range(len(obs))]
                    )
                    # Set to all agents after the per-agent draws, which reset the shared distribution object.
                    box = self.box_distribution(policy, self.dist, params)
                log_probs = box.log_prob(actions)
            else:
                # Row after row: agent 0's copies first, as N calls of multinomial one after the other draw them.
                actions, log_probs = sample_categorical(_normalised(params))
        numpy_actions = actions.cpu().numpy()
        return [(numpy_actions[i], log_probs[i]) for i in range(len(obs))]


def _training_data(
    models: Sequence[Learner],
) -> tuple[dict[str, th.Tensor], list[list[th.Tensor]], list[list[th.Tensor]]]:
    """:return: the agents' rollouts stacked, ``(N, n_samples, ...)`` per field; each agent's sample order per
    epoch, drawn as its own ``get()`` draws them; and each agent's entropy noise per minibatch (squashed Gaussian
    only; else empty), drawn as its own ``evaluate_actions`` draws it"""
    samples, orders, noises = [], [], []
    for model in models:
        buf = model.rollout_buffer
        buf.prepare_training()
        n_samples = buf.buffer_size * buf.n_envs
        with model.random_streams():
            orders.append([th.as_tensor(buf.permutation()) for _ in range(model.n_epochs)])
            noise = []
            if isinstance(model.policy.action_dist, SquashedGaussianDistribution):
                shape = model.policy.action_dist.action_dim
                for _ in range(model.n_epochs):
                    for start in range(0, n_samples, model.batch_size):
                        rows = min(model.batch_size, n_samples - start)
                        noise.append(th.empty((rows, shape), device=model.device).normal_())
            noises.append(noise)
        everything = buf._get_samples(np.arange(n_samples))
        samples.append((everything, model._critic_batch_input(everything)))
    discrete = isinstance(models[0].action_space, spaces.Discrete)
    fields = {
        "obs": th.stack([s[0].observations for s in samples]),
        "actions": th.stack([s[0].actions.long().flatten() if discrete else s[0].actions for s in samples]),
        "old_log_prob": th.stack([s[0].old_log_prob for s in samples]),
        "advantages": th.stack([s[0].advantages for s in samples]),
        "returns": th.stack([s[0].returns for s in samples]),
        "critic_x": th.stack([s[1] for s in samples]),
    }
    return fields, orders, noises


class StackedMinibatches:
    """
    Alike agents' minibatches stacked, for :func:`~sb3_deco.common.agent.update_loop.run_update`: each agent's samples
    in the order its own ``get()`` draws them, one batched pass of all actors and critics, each agent's own
    gradient-norm clip and one optimiser step over the stacked parameters, written back at the end.

    :param models: alike learners whose rollout buffers are ready for training
    """

    def __init__(self, models: Sequence[Learner]):
        first = models[0]
        self.first, self.policy, self.n_agents = first, first.policy, len(models)
        # Like the per-agent update, which flattens the buffer in its first get(): with no epochs, nothing is touched.
        fields, self.orders, self.noises = _training_data(models) if first.n_epochs > 0 else ({}, [], [])
        # Every agent's samples in one flat block, agent i's at rows i * n_samples + j: each minibatch is then one
        # index_select per field, about twice as fast as indexing (agent, sample) pairs.
        n_samples = len(fields["obs"][0]) if fields else 0
        self.flat = {name: data.reshape(self.n_agents * n_samples, *data.shape[2:]) for name, data in fields.items()}
        self.offsets = th.arange(self.n_agents, device=first.device).unsqueeze(1) * n_samples
        self.stack = _StackedParameters([m.policy.optimizer for m in models])
        self.optimizer = self.stack.optimizer
        self.dist = copy.copy(self.policy.action_dist)
        self.minibatch = 0

    def passes(self, epoch: int, critic_only: bool) -> Iterator[ForwardPass]:
        if critic_only:
            raise ValueError("critic-only epochs are not stacked: stacking_obstacle() sends such teams agent by agent")
        first, policy, stack, dist, n_agents = self.first, self.policy, self.stack, self.dist, self.n_agents
        order = th.stack([agent_orders[epoch] for agent_orders in self.orders])
        for start in range(0, order.shape[1], first.batch_size):
            index = order[:, start : start + first.batch_size]
            rows = (index + self.offsets).reshape(-1)  # agent i's samples index[i]
            mini = {
                name: data.index_select(0, rows).reshape(n_agents, -1, *data.shape[1:])
                for name, data in self.flat.items()
            }
            actions = mini["actions"]
            params = stack.action_params(policy, mini["obs"])
            critic_x = mini["critic_x"]
            entropy: th.Tensor | None
            if isinstance(dist, BoundedDistribution):
                box = stack.box_distribution(policy, dist, params)
                log_prob = box.log_prob(actions)
                if isinstance(box, SquashedGaussianDistribution):
                    entropy = box.entropy(th.stack([agent_noise[self.minibatch] for agent_noise in self.noises]))
                else:
                    entropy = box.entropy()
                if first._q_takes_action and not first.joint_critic:
                    own = dist.env_action(actions.float()).reshape(n_agents, actions.shape[1], -1)
                    critic_x = th.cat([critic_x, own], dim=-1)
            else:
                log_prob, entropy = categorical_log_prob_entropy(_normalised(params), actions)
            self.minibatch += 1
            values = stack.mlp(policy.critic, critic_x)  # type: ignore[arg-type]
            if first.critic_kind == "q" and not first.joint_critic and not first._q_takes_action:
                values = values.gather(-1, actions.unsqueeze(-1))
            yield ForwardPass(
                log_prob, entropy, mini["old_log_prob"], mini["advantages"], values.squeeze(-1), mini["returns"]
            )

    def clip_gradients(self, max_norm: float, critic_only: bool) -> None:
        self.stack.clip_gradients(max_norm)

    def finish(self, agents: Sequence[int] | None = None) -> None:
        """Write the stepped parameters and optimiser states back into every agent's own tensors (or those given)."""
        self.stack.write_back(agents)


def train_stacked(models: Sequence[Learner]) -> None:
    """
    Run every agent's ``train()`` (the actor-critic step of each iteration) as one stacked update: the loop of
    :func:`~sb3_deco.common.agent.update_loop.run_update` on :class:`StackedMinibatches`. The caller checks
    :func:`stacking_obstacle` first, and sets the learning rates and the training mode.

    :param models: alike learners whose rollout buffers are ready for training
    """
    run_update(models, StackedMinibatches(models))
