"""Exact analysis of :class:`sb3_deco_envs.random_mdp.RandomNetworkedMDP`, vectorised over the ``A^N`` joint actions.

For a set of per-agent policy tables: :func:`stationary_distribution`, :func:`average_reward` (``J(π)``),
:func:`relative_values` (Eq. 2 of the paper), :func:`truncated_q` (Definition 1, Eq. 4); over all centralised
policies :func:`optimal_average_reward` (``J*``); and :func:`boltzmann_policy_ceiling`, the best ``J`` of the linear
Boltzmann class by exact gradient ascent. The env itself lives in :mod:`sb3_deco_envs.random_mdp`; these functions
enumerate joint actions, so they are for the small instances the paper uses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sb3_deco_envs.random_mdp import PolicyTables, RandomNetworkedMDP

__all__ = [
    "OptimalSolution",
    "RelativeValues",
    "agent_average_rewards",
    "average_reward",
    "average_reward_joint",
    "boltzmann_policy_ceiling",
    "joint_policy_table",
    "optimal_average_reward",
    "optimal_solution",
    "relative_values",
    "relative_values_joint",
    "stationary_distribution",
    "stationary_distribution_joint",
    "truncated_q",
    "uniform_policies",
]


@dataclass(frozen=True)
class RelativeValues:
    """Exact average-reward quantities of one policy for the team reward ``r̄``.

    ``v`` and ``q`` are the sums of Eq. 2, ``Σ_t E[r̄_t − J]``. They solve the Poisson equation
    ``Q = r̄ − J + P V``, ``V = Σ_a π Q``, which fixes them only up to a common constant; the sums of
    Eq. 2 are the solution with ``Σ_s d_π(s) V(s) = 0``, the centring used here.

    :param gain: ``J(π)``, the long-run average team reward
    :param stationary: ``d_π``, shape ``(S,)``
    :param v: relative state values ``V(s)``, shape ``(S,)``
    :param q: relative action values ``Q(s, a)`` on the joint action, shape ``(S, A_1, ..., A_N)``
    """

    gain: float
    stationary: np.ndarray
    v: np.ndarray
    q: np.ndarray


@dataclass(frozen=True)
class OptimalSolution:
    """Optimal average-reward solution over all centralised (joint) policies.

    :param gain: ``J*``
    :param joint_actions: optimal flat joint-action index per state, shape ``(S,)``
    :param actions: the same as per-agent actions, shape ``(S, N)``
    :param policies: the same as N deterministic per-agent tables, shape ``(N, S, A)`` (a
        deterministic joint policy is always a product of deterministic per-agent ones)
    :param bias: relative values ``h`` of the optimal policy, ``J* + h(s) = max_a [r̄(s,a) + P h]``,
        centred by its stationary distribution; shape ``(S,)``
    """

    gain: float
    joint_actions: np.ndarray
    actions: np.ndarray
    policies: np.ndarray
    bias: np.ndarray


def uniform_policies(env: RandomNetworkedMDP) -> list[np.ndarray]:
    """Uniform per-agent policy tables.

    :param env: the MDP
    :return: N arrays of shape ``(S, A)`` filled with ``1/A``
    """
    return [np.full((env.n_states, env.n_actions), 1.0 / env.n_actions) for _ in range(env.n_agents)]


def _check_policies(env: RandomNetworkedMDP, policies: PolicyTables) -> np.ndarray:
    tables = np.asarray(policies, dtype=np.float64)
    expected = (env.n_agents, env.n_states, env.n_actions)
    if tables.shape != expected:
        raise ValueError(f"policies must have shape {expected} (N tables of (S, A)), got {tables.shape}")
    if tables.min() < 0 or not np.allclose(tables.sum(axis=-1), 1.0, atol=1e-8):
        raise ValueError("every policy row pi^i(s, .) must be a probability vector")
    return tables


def _check_joint(env: RandomNetworkedMDP, joint_table: np.ndarray) -> np.ndarray:
    table = np.asarray(joint_table, dtype=np.float64)
    if table.shape not in [(env.n_states, *env.joint_shape), (env.n_states, env.n_joint_actions)]:
        raise ValueError(
            f"joint_table must have shape {(env.n_states, *env.joint_shape)} or "
            f"{(env.n_states, env.n_joint_actions)}, got {table.shape}"
        )
    flat = table.reshape(env.n_states, env.n_joint_actions)
    if flat.min() < 0 or not np.allclose(flat.sum(axis=-1), 1.0, atol=1e-8):
        raise ValueError("every joint_table row pi(s, .) must be a probability vector")
    return flat


def joint_policy_table(policies: PolicyTables) -> np.ndarray:
    """Joint policy ``π(a|s) = Π_i π^i(a^i|s)`` of independent per-agent policies.

    :param policies: N per-agent tables ``policies[i][s, a^i]``, each of shape ``(S, A)``
    :return: joint probabilities, shape ``(S, A_1, ..., A_N)``
    """
    tables = np.asarray(policies, dtype=np.float64)
    if tables.ndim != 3:
        raise ValueError(f"policies must be N tables of shape (S, A), got an array of shape {tables.shape}")
    n_agents, n_states, _ = tables.shape
    joint = tables[0]
    for i in range(1, n_agents):
        # Outer product over the action axes, state by state: (S, A_1..A_i) x (S, A_{i+1}).
        joint = joint[..., None] * tables[i].reshape((n_states,) + (1,) * i + (-1,))
    return joint


def _stationary(p_pi: np.ndarray) -> np.ndarray:
    # Solve d (P − I) = 0 with Σ d = 1 by replacing one balance equation (unique since P_π > 0).
    n = p_pi.shape[0]
    system = p_pi.T - np.eye(n)
    system[-1] = 1.0
    rhs = np.zeros(n)
    rhs[-1] = 1.0
    d = np.linalg.solve(system, rhs)
    return np.clip(d, 0.0, None) / np.clip(d, 0.0, None).sum()


def _evaluate_flat(env: RandomNetworkedMDP, pi: np.ndarray) -> RelativeValues:
    """Exact evaluation of a flat joint policy ``pi`` of shape ``(S, A^N)``."""
    n = env.n_states
    p_pi = np.einsum("sj,sjt->st", pi, env.transition_flat)
    r_pi = np.einsum("sj,sj->s", pi, env.team_mean_reward_flat)
    d = _stationary(p_pi)
    gain = float(d @ r_pi)
    # (I − P_π + 1 d^T) V = r_π − J has the unique solution with d·V = 0 (d^T times the matrix is d^T).
    v = np.linalg.solve(np.eye(n) - p_pi + np.outer(np.ones(n), d), r_pi - gain)
    q = env.team_mean_reward_flat - gain + env.transition_flat @ v
    return RelativeValues(gain=gain, stationary=d, v=v, q=q.reshape((n, *env.joint_shape)))


def stationary_distribution_joint(env: RandomNetworkedMDP, joint_table: np.ndarray) -> np.ndarray:
    """Stationary state distribution of a general joint policy.

    :param env: the MDP
    :param joint_table: ``π(a|s)``, shape ``(S, A_1, ..., A_N)`` or flat ``(S, A^N)``
    :return: ``d_π``, shape ``(S,)``
    """
    pi = _check_joint(env, joint_table)
    return _stationary(np.einsum("sj,sjt->st", pi, env.transition_flat))


def stationary_distribution(env: RandomNetworkedMDP, policies: PolicyTables) -> np.ndarray:
    """Stationary state distribution ``d_π`` of independent per-agent policies.

    :param env: the MDP
    :param policies: N per-agent tables of shape ``(S, A)``
    :return: ``d_π``, shape ``(S,)``
    """
    return stationary_distribution_joint(env, joint_policy_table(_check_policies(env, policies)))


def average_reward_joint(env: RandomNetworkedMDP, joint_table: np.ndarray) -> float:
    """Long-run average team reward of a general (possibly correlated) joint policy.

    :param env: the MDP
    :param joint_table: ``π(a|s)``, shape ``(S, A_1, ..., A_N)`` or flat ``(S, A^N)``
    :return: ``J(π) = Σ_s d_π(s) Σ_a π(a|s) r̄(s, a)``
    """
    return _evaluate_flat(env, _check_joint(env, joint_table)).gain


def average_reward(env: RandomNetworkedMDP, policies: PolicyTables) -> float:
    """Long-run globally averaged reward ``J(π)`` (Eq. 1) of independent per-agent policies.

    :param env: the MDP
    :param policies: N per-agent tables of shape ``(S, A)``
    :return: ``J(π) = Σ_s d_π(s) Σ_a π(a|s) r̄(s, a)`` with ``r̄`` the agents' mean of ``mean_reward``
    """
    return average_reward_joint(env, joint_policy_table(_check_policies(env, policies)))


def agent_average_rewards(env: RandomNetworkedMDP, policies: PolicyTables) -> np.ndarray:
    """Each agent's own long-run average reward ``μ^i_π``; their mean is ``J(π)``.

    :param env: the MDP
    :param policies: N per-agent tables of shape ``(S, A)``
    :return: ``μ_π``, shape ``(N,)``
    """
    pi = joint_policy_table(_check_policies(env, policies)).reshape(env.n_states, env.n_joint_actions)
    d = _stationary(np.einsum("sj,sjt->st", pi, env.transition_flat))
    return np.einsum("s,sj,nsj->n", d, pi, env.mean_reward_flat)


def relative_values_joint(env: RandomNetworkedMDP, joint_table: np.ndarray) -> RelativeValues:
    """Exact relative values (Eq. 2) of a general joint policy; see :class:`RelativeValues`.

    :param env: the MDP
    :param joint_table: ``π(a|s)``, shape ``(S, A_1, ..., A_N)`` or flat ``(S, A^N)``
    """
    return _evaluate_flat(env, _check_joint(env, joint_table))


def relative_values(env: RandomNetworkedMDP, policies: PolicyTables) -> RelativeValues:
    """Exact ``J``, ``d_π``, ``V(s)`` and joint ``Q(s, a)`` (Eq. 2) of independent per-agent policies.

    Centred so that ``Σ_s d_π(s) V(s) = 0``: average-reward values are defined only up to a
    constant, and this choice makes them equal to the sums of Eq. 2.

    :param env: the MDP
    :param policies: N per-agent tables of shape ``(S, A)``
    :return: a :class:`RelativeValues` with ``q`` of shape ``(S, A_1, ..., A_N)`` and ``v`` of ``(S,)``
    """
    return relative_values_joint(env, joint_policy_table(_check_policies(env, policies)))


def truncated_q(env: RandomNetworkedMDP, policies: PolicyTables, values: RelativeValues | None = None) -> np.ndarray:
    """Exact truncated action values ``Q̃^i(s, a^i)`` of Definition 1 (Eq. 4).

    ``Q̃^i(s, a^i) = Σ_{a^{-i}} π^{-i}(a^{-i}|s) Q(s, (a^i, a^{-i}))``: the joint ``Q`` with the other
    agents' actions averaged out under their policies. Same centring as :func:`relative_values`, so
    ``Σ_{a^i} π^i(a^i|s) Q̃^i(s, a^i) = V(s)`` for every agent.

    :param env: the MDP
    :param policies: N per-agent tables of shape ``(S, A)``
    :param values: ``relative_values(env, policies)`` if already computed
    :return: shape ``(N, S, A)``
    """
    tables = _check_policies(env, policies)
    q = (values if values is not None else relative_values(env, tables)).q
    n_agents, n_states, n_actions = tables.shape
    out = np.empty((n_agents, n_states, n_actions))
    for i in range(n_agents):
        weighted = q
        for j in range(n_agents):
            if j != i:
                shape = [n_states] + [1] * n_agents
                shape[1 + j] = n_actions
                weighted = weighted * tables[j].reshape(shape)
        other_axes = tuple(1 + j for j in range(n_agents) if j != i)
        out[i] = weighted.sum(axis=other_axes)
    return out


def optimal_solution(env: RandomNetworkedMDP, max_iterations: int = 1000, tol: float = 1e-10) -> OptimalSolution:
    """Solve the centralised average-reward MDP on the joint action by policy iteration.

    Policy iteration is exact and ends in a few iterations here. Every transition entry is positive,
    so every policy is unichain and the optimal gain ``J*`` is the same from every state.

    :param env: the MDP
    :param max_iterations: cap on improvement steps (a ``RuntimeError`` if reached)
    :param tol: an action is only replaced by one whose value is higher by more than ``tol``, which
        stops ties from cycling
    :return: an :class:`OptimalSolution`
    """
    n_states = env.n_states
    states = np.arange(n_states)
    r = env.team_mean_reward_flat
    actions = r.argmax(axis=1)  # greedy one-step start
    for _ in range(max_iterations):
        pi = np.zeros((n_states, env.n_joint_actions))
        pi[states, actions] = 1.0
        evaluation = _evaluate_flat(env, pi)
        q = r + env.transition_flat @ evaluation.v
        best = q.argmax(axis=1)
        improve = q[states, best] > q[states, actions] + tol
        if not improve.any():
            per_agent = env.joint_action_from_index(actions)
            policies = np.zeros((env.n_agents, n_states, env.n_actions))
            for i in range(env.n_agents):
                policies[i, states, per_agent[:, i]] = 1.0
            return OptimalSolution(
                gain=evaluation.gain,
                joint_actions=actions.copy(),
                actions=per_agent,
                policies=policies,
                bias=evaluation.v,
            )
        actions = np.where(improve, best, actions)
    raise RuntimeError(f"policy iteration did not converge in {max_iterations} iterations")


def boltzmann_policy_ceiling(
    env: RandomNetworkedMDP, steps: int = 1500, lr: float = 0.05, restarts: int = 4, seed: int = 0
) -> tuple[float, np.ndarray]:
    """The best ``J`` of the linear Boltzmann policy class ``π^i(b|s) ∝ exp(θ^i · f^i(s, b))``.

    Exact gradient ascent on ``J(θ)`` (autograd through the stationary distribution), with Adam, from
    ``θ = 0`` and from ``restarts`` random starts; returns the best. ``J`` is not concave in ``θ``, so this is a
    lower bound on the class's supremum, and an upper reference for what a learner on these features can reach.

    :param env: the MDP (its ``policy_features``)
    :param steps: Adam steps per start
    :param lr: Adam's step size
    :param restarts: random starts besides ``θ = 0``
    :param seed: seed of the random starts
    :return: the best ``J`` and its ``θ`` of shape ``(N, L)``
    """
    import torch as th

    features = th.as_tensor(env.policy_features, dtype=th.float64)  # (N, S, A, L)
    transition = th.as_tensor(env.transition_flat, dtype=th.float64)  # (S, A^N, S)
    reward = th.as_tensor(env.team_mean_reward_flat, dtype=th.float64)  # (S, A^N)
    n_states = env.n_states
    ones = th.ones(1, n_states, dtype=th.float64)

    def gain(theta: th.Tensor) -> th.Tensor:
        probs = th.softmax((features * theta[:, None, None, :]).sum(-1), dim=-1)  # (N, S, A)
        joint = probs[0]
        for i in range(1, env.n_agents):
            joint = (joint.unsqueeze(-1) * probs[i].unsqueeze(1)).reshape(n_states, -1)
        p_pi = th.einsum("sj,sjt->st", joint, transition)
        # d (P − I) = 0 with Σ d = 1: replace one balance equation by the normalisation.
        system = th.cat([(p_pi.T - th.eye(n_states, dtype=th.float64))[:-1], ones])
        rhs = th.zeros(n_states, dtype=th.float64)
        rhs[-1] = 1.0
        d = th.linalg.solve(system, rhs)
        return d @ (joint * reward).sum(-1)

    rng = np.random.default_rng(seed)
    shape = env.policy_features.shape[0], env.policy_features.shape[-1]
    best_j, best_theta = -np.inf, np.zeros(shape)
    for start in range(restarts + 1):
        init = np.zeros(shape) if start == 0 else rng.normal(0.0, 1.0, size=shape)
        theta = th.tensor(init, dtype=th.float64, requires_grad=True)
        optimizer = th.optim.Adam([theta], lr=lr)
        for _ in range(steps):
            optimizer.zero_grad()
            (-gain(theta)).backward()
            optimizer.step()
        with th.no_grad():
            j = float(gain(theta))
        if j > best_j:
            best_j, best_theta = j, theta.detach().numpy().copy()
    return best_j, best_theta


def optimal_average_reward(env: RandomNetworkedMDP) -> float:
    """``J*``: the best long-run average team reward over all centralised joint policies.

    :param env: the MDP
    """
    return optimal_solution(env).gain
