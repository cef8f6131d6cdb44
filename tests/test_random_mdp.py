"""Tests of the networked random MDP (Sec. 5.1) and its exact evaluation."""

from __future__ import annotations

import itertools
import pickle

import networkx as nx
import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

from sb3_deco_envs import random_mdp
from sb3_deco_envs.random_mdp import RandomNetworkedMDP, random_connected_graph
from sb3_deco_envs.random_mdp_exact import (
    agent_average_rewards,
    average_reward,
    average_reward_joint,
    joint_policy_table,
    optimal_average_reward,
    optimal_solution,
    relative_values,
    stationary_distribution,
    truncated_q,
    uniform_policies,
)


def random_policies(env: RandomNetworkedMDP, seed: int, concentration: float = 0.5) -> np.ndarray:
    """Non-uniform per-agent tables (N, S, A); a small Dirichlet concentration makes them peaked."""
    rng = np.random.default_rng(seed)
    return rng.dirichlet(np.full(env.n_actions, concentration), size=(env.n_agents, env.n_states))


def simulate_team_reward(
    env: RandomNetworkedMDP, policies: np.ndarray, n_chains: int, n_steps: int, seed: int
) -> tuple[float, float, np.ndarray]:
    """Vectorised Monte Carlo over independent chains on the env's own tables.

    Returns the mean team reward, its standard error (from the spread of per-chain means) and the
    empirical state frequencies. A short burn-in removes the initial-state bias.
    """
    rng = np.random.default_rng(seed)
    cdf_agents = np.cumsum(policies, axis=-1)  # (N, S, A)
    cdf_next = np.cumsum(env.transition_flat, axis=-1)  # (S, J, S)
    states = rng.integers(env.n_states, size=n_chains)
    burn_in = 20
    totals = np.zeros(n_chains)
    visits = np.zeros(env.n_states)
    for t in range(burn_in + n_steps):
        u = rng.random((env.n_agents, n_chains))
        actions = (u[..., None] > cdf_agents[:, states]).sum(-1)  # (N, M)
        actions = np.minimum(actions, env.n_actions - 1)
        joint = np.ravel_multi_index(tuple(actions), env.joint_shape)
        rewards = env.mean_reward_flat[:, states, joint] + rng.uniform(-0.5, 0.5, size=(env.n_agents, n_chains))
        if t >= burn_in:
            totals += rewards.mean(axis=0)
            visits += np.bincount(states, minlength=env.n_states)
        v = rng.random(n_chains)
        states = np.minimum((v[:, None] > cdf_next[states, joint]).sum(-1), env.n_states - 1)
    chain_means = totals / n_steps
    return (
        float(chain_means.mean()),
        float(chain_means.std(ddof=1) / np.sqrt(n_chains)),
        visits / visits.sum(),
    )


# --- PettingZoo API -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs",
    [
        {"max_steps": 40},
        {"n_agents": 3, "n_states": 4, "n_actions": 3, "max_steps": 25, "seed": 7},
        {},  # continuing: the API test simply runs num_cycles steps
    ],
)
def test_parallel_api(kwargs):
    env = random_mdp.parallel_env(**kwargs)
    parallel_api_test(env, num_cycles=60)


def test_parallel_seed():
    parallel_seed_test(lambda: random_mdp.parallel_env(max_steps=30), num_cycles=30)


def test_spaces_agents_and_state():
    env = RandomNetworkedMDP(n_agents=4, n_states=6, n_actions=3)
    assert env.possible_agents == ["agent_0", "agent_1", "agent_2", "agent_3"]
    assert env.agents == []
    for agent in env.possible_agents:
        assert env.observation_space(agent) is env.observation_space(agent)
        assert env.observation_space(agent).n == 6
        assert env.action_space(agent).n == 3
    assert env.state_space.n == 6
    obs, infos = env.reset(seed=3)
    assert env.agents == env.possible_agents
    assert set(obs) == set(infos) == set(env.possible_agents)
    assert len({int(o) for o in obs.values()}) == 1  # every agent sees the same global state
    assert isinstance(env.state(), np.int64)
    assert env.state() == obs["agent_0"]
    assert env.observation_space("agent_0").contains(obs["agent_0"])


def test_step_rewards_transitions_and_truncation():
    env = RandomNetworkedMDP(n_agents=3, n_states=5, n_actions=2, seed=1, max_steps=400)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=11)
    s = int(obs["agent_0"])
    for t in range(1, 401):
        actions = {agent: int(rng.integers(2)) for agent in env.agents}
        obs, rewards, terminations, truncations, infos = env.step(actions)
        a = tuple(actions[agent] for agent in env.possible_agents)
        # Reward at step t is for (s_t, a_t): mean_reward at the pre-step state plus U[-0.5, 0.5] noise.
        noise = np.array([rewards[f"agent_{i}"] - env.mean_reward[(i, s, *a)] for i in range(3)])
        assert np.all(np.abs(noise) <= 0.5)
        team = infos["agent_0"]["team_reward"]
        assert team == pytest.approx(np.mean(list(rewards.values())))
        assert all(info["team_reward"] == team for info in infos.values())
        assert not any(terminations.values())
        assert all(truncations[agent] == (t == 400) for agent in truncations)
        s = int(obs["agent_0"])
        assert env.state() == s
    assert env.agents == []
    with pytest.raises(RuntimeError):
        env.step({agent: 0 for agent in env.possible_agents})


def test_env_transition_frequencies_match_table():
    # Repeat one joint action on a tiny instance; the observed s -> s' frequencies must be P(. | s, a).
    env = RandomNetworkedMDP(n_agents=2, n_states=3, n_actions=2, seed=4)
    env.reset(seed=0)
    counts = np.zeros((3, 3))
    s = int(env.state())
    for _ in range(30_000):
        obs, *_ = env.step({"agent_0": 1, "agent_1": 0})
        counts[s, int(obs["agent_0"])] += 1
        s = int(obs["agent_0"])
    empirical = counts / counts.sum(axis=1, keepdims=True)
    np.testing.assert_allclose(empirical, env.transition[:, 1, 0, :], atol=0.03)


def test_invalid_actions_raise():
    env = RandomNetworkedMDP(n_agents=2, n_states=3)
    env.reset(seed=0)
    with pytest.raises(ValueError):
        env.step({"agent_0": 0})
    with pytest.raises(ValueError):
        env.step({"agent_0": 0, "agent_1": 2})


def test_trajectory_seeding():
    def rollout(env, seed):
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(5)
        states, rewards = [int(obs["agent_0"])], []
        for _ in range(100):
            obs, rew, *_ = env.step({agent: int(rng.integers(2)) for agent in env.agents})
            states.append(int(obs["agent_0"]))
            rewards.append(list(rew.values()))
        return np.array(states), np.array(rewards)

    env_a, env_b = RandomNetworkedMDP(seed=0), RandomNetworkedMDP(seed=0)
    s1, r1 = rollout(env_a, 42)
    s2, r2 = rollout(env_b, 42)
    np.testing.assert_array_equal(s1, s2)
    np.testing.assert_array_equal(r1, r2)
    s3, r3 = rollout(env_a, 43)
    assert not np.array_equal(r1, r3)
    # reset(seed) seeds only the trajectory; the MDP instance is untouched.
    np.testing.assert_array_equal(env_a.transition, RandomNetworkedMDP(seed=0).transition)


# --- tables -------------------------------------------------------------------------------------------


def test_table_shapes_and_ranges():
    env = RandomNetworkedMDP()
    N, S, A, J = 10, 10, 2, 1024
    assert env.n_joint_actions == J
    assert env.transition.shape == (S, *(A,) * N, S)
    assert env.transition_flat.shape == (S, J, S)
    np.testing.assert_allclose(env.transition.sum(axis=-1), 1.0, atol=1e-12)
    assert env.transition.min() > 0
    assert env.mean_reward.shape == (N, S, *(A,) * N)
    assert 0 <= env.mean_reward.min() and env.mean_reward.max() <= 4
    # U[0, 4] has mean 2 and std 4/sqrt(12); 10 * 10 * 1024 draws pin both down.
    assert env.mean_reward.mean() == pytest.approx(2.0, abs=0.02)
    assert env.mean_reward.std() == pytest.approx(4 / np.sqrt(12), abs=0.02)
    assert env.team_mean_reward.shape == (S, *(A,) * N)
    np.testing.assert_allclose(env.team_mean_reward, env.mean_reward.mean(axis=0))
    assert env.policy_features.shape == (N, S, A, 6)
    assert env.reward_features.shape == (S, *(A,) * N, 12)
    assert env.reward_features_flat.shape == (S, J, 12)
    assert env.state_features.shape == (S, 5)
    for table in [env.policy_features, env.reward_features, env.state_features]:
        assert 0 <= table.min() and table.max() <= 1
    small = RandomNetworkedMDP(n_agents=3, n_states=4, n_actions=3, policy_feature_dim=2, reward_feature_dim=7)
    assert small.transition.shape == (4, 3, 3, 3, 4)
    assert small.policy_features.shape == (3, 4, 3, 2)
    assert small.reward_features.shape == (4, 3, 3, 3, 7)


def test_tables_fixed_by_seed_and_copies():
    names = ["transition", "mean_reward", "policy_features", "reward_features", "state_features"]
    a, b, c = RandomNetworkedMDP(seed=3), RandomNetworkedMDP(seed=3), RandomNetworkedMDP(seed=4)
    for name in names:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert not np.allclose(getattr(a, name), getattr(c, name))
    # EzPickle: copies from the constructor kwargs (and pickling) rebuild the same instance.
    copy = type(a)(*a._ezpickle_args, **a._ezpickle_kwargs)
    clone = pickle.loads(pickle.dumps(RandomNetworkedMDP(seed=3, max_steps=9, n_agents=4)))
    assert clone.max_steps == 9 and clone.n_agents == 4
    np.testing.assert_array_equal(clone.transition, RandomNetworkedMDP(seed=3, n_agents=4).transition)
    for name in names:
        np.testing.assert_array_equal(getattr(a, name), getattr(copy, name))


def test_invalid_constructor_arguments():
    with pytest.raises(ValueError):
        RandomNetworkedMDP(n_agents=0)
    with pytest.raises(ValueError):
        RandomNetworkedMDP(max_steps=0)
    with pytest.raises(ValueError):
        RandomNetworkedMDP(n_agents=30)  # 2^30 joint actions


def test_joint_action_index():
    env = RandomNetworkedMDP(n_agents=3, n_states=2, n_actions=3)
    assert env.joint_action_index([0, 0, 0]) == 0
    assert env.joint_action_index([0, 0, 1]) == 1
    assert env.joint_action_index([1, 0, 0]) == 9  # agent_0 is the most significant digit
    assert env.joint_action_index({"agent_0": 2, "agent_1": 1, "agent_2": 0}) == 21
    all_actions = np.array(list(itertools.product(range(3), repeat=3)))
    idx = env.joint_action_index(all_actions)
    np.testing.assert_array_equal(idx, np.arange(27))
    np.testing.assert_array_equal(env.joint_action_from_index(idx), all_actions)
    s, a = 1, (2, 0, 1)
    assert env.transition_flat[s, env.joint_action_index(a), 0] == env.transition[(s, *a, 0)]
    assert env.reward_features_flat[s, env.joint_action_index(a), 3] == env.reward_features[(s, *a, 3)]


# --- exact evaluation ---------------------------------------------------------------------------------


def test_joint_policy_table():
    env = RandomNetworkedMDP(n_agents=3, n_states=4, n_actions=3)
    pols = random_policies(env, 0)
    joint = joint_policy_table(pols)
    assert joint.shape == (4, 3, 3, 3)
    np.testing.assert_allclose(joint.reshape(4, -1).sum(axis=1), 1.0)
    for s, a in itertools.product(range(4), itertools.product(range(3), repeat=3)):
        assert joint[(s, *a)] == pytest.approx(pols[0, s, a[0]] * pols[1, s, a[1]] * pols[2, s, a[2]])
    assert len(uniform_policies(env)) == 3
    np.testing.assert_allclose(joint_policy_table(uniform_policies(env)), 1 / 27)


def test_policy_validation():
    env = RandomNetworkedMDP(n_agents=2, n_states=3)
    with pytest.raises(ValueError):
        average_reward(env, np.full((2, 3, 2), 0.7))  # rows do not sum to 1
    with pytest.raises(ValueError):
        average_reward(env, np.full((3, 3, 2), 0.5))  # wrong number of agents


@pytest.mark.parametrize("which", ["uniform", "peaked", "optimal"])
def test_average_reward_matches_simulation(which):
    env = RandomNetworkedMDP(seed=0)
    if which == "uniform":
        pols = np.asarray(uniform_policies(env))
    elif which == "peaked":
        pols = random_policies(env, 1, concentration=0.3)
    else:
        pols = optimal_solution(env).policies
    exact = average_reward(env, pols)
    estimate, stderr, freqs = simulate_team_reward(env, pols, n_chains=1000, n_steps=200, seed=2)
    assert abs(estimate - exact) / exact < 0.01
    assert abs(estimate - exact) < 6 * stderr  # far tighter than 1%: the check has teeth
    # 200k visits: per-state frequency std is under 1e-3; d* is far from uniform (by up to 0.075).
    np.testing.assert_allclose(freqs, stationary_distribution(env, pols), atol=0.004)
    np.testing.assert_allclose(agent_average_rewards(env, pols).mean(), exact)


def test_average_reward_matches_env_steps():
    # The same check through env.step itself (the env's own sampler and reward noise).
    env = RandomNetworkedMDP(seed=0)
    pols = random_policies(env, 3, concentration=0.3)
    cdf = np.cumsum(pols, axis=-1)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    total, n_steps = 0.0, 20_000
    for _ in range(n_steps):
        s = int(obs["agent_0"])
        u = rng.random(env.n_agents)
        acts = np.minimum((u[:, None] > cdf[:, s]).sum(-1), env.n_actions - 1)
        obs, _, _, _, infos = env.step({f"agent_{i}": int(acts[i]) for i in range(env.n_agents)})
        total += infos["agent_0"]["team_reward"]
    exact = average_reward(env, pols)
    # Team-reward std is about 0.4 per step, so 20k near-independent steps give a std error near 0.003.
    assert abs(total / n_steps - exact) < 0.015


@pytest.mark.parametrize("seed", range(5))
def test_optimal_average_reward_brute_force(seed):
    env = RandomNetworkedMDP(n_agents=2, n_states=3, n_actions=2, seed=seed)
    S, J = 3, 4
    # Every deterministic joint policy: one joint action per state, 4^3 = 64 of them.
    joint_values = []
    for choice in itertools.product(range(J), repeat=S):
        table = np.zeros((S, J))
        table[np.arange(S), choice] = 1.0
        joint_values.append(average_reward_joint(env, table))
    # A deterministic joint action per state is a product of per-agent deterministic choices, so the
    # 2^3 x 2^3 = 64 deterministic per-agent product policies are exactly the same set.
    eye = np.eye(2)
    product_values = []
    for c0, c1 in itertools.product(itertools.product(range(2), repeat=S), repeat=2):
        product_values.append(average_reward(env, np.stack([eye[list(c0)], eye[list(c1)]])))
    np.testing.assert_allclose(sorted(joint_values), sorted(product_values), atol=1e-12)
    j_star = optimal_average_reward(env)
    assert j_star == pytest.approx(max(joint_values), abs=1e-10)
    # Stochastic policies (product or correlated) never beat J*.
    rng = np.random.default_rng(seed)
    for _ in range(20):
        assert average_reward(env, random_policies(env, int(rng.integers(1 << 30)))) <= j_star + 1e-12
        assert average_reward_joint(env, rng.dirichlet(np.ones(J), size=S)) <= j_star + 1e-12


def test_optimal_solution_default_instance():
    env = RandomNetworkedMDP(seed=0)
    sol = optimal_solution(env)
    assert average_reward(env, sol.policies) == pytest.approx(sol.gain, abs=1e-12)
    np.testing.assert_array_equal(env.joint_action_index(sol.actions), sol.joint_actions)
    # Average-reward Bellman optimality: J* + h(s) = max_a [r̄(s, a) + Σ_s' P(s'|s, a) h(s')].
    backup = (env.team_mean_reward_flat + env.transition_flat @ sol.bias).max(axis=1)
    np.testing.assert_allclose(sol.gain + sol.bias, backup, atol=1e-10)
    assert sol.gain > average_reward(env, uniform_policies(env)) + 0.5


def test_relative_values_poisson_equation():
    env = RandomNetworkedMDP(seed=0)
    pols = random_policies(env, 7)
    rv = relative_values(env, pols)
    S, J = env.n_states, env.n_joint_actions
    pi = joint_policy_table(pols).reshape(S, J)
    q = rv.q.reshape(S, J)
    assert rv.q.shape == (S, *env.joint_shape) and rv.v.shape == (S,)
    p_pi = np.einsum("sj,sjt->st", pi, env.transition_flat)
    r_pi = (pi * env.team_mean_reward_flat).sum(axis=1)
    np.testing.assert_allclose(rv.stationary @ p_pi, rv.stationary, atol=1e-12)
    assert rv.gain == pytest.approx(rv.stationary @ r_pi)
    assert rv.gain == pytest.approx(average_reward(env, pols))
    np.testing.assert_allclose(q, env.team_mean_reward_flat - rv.gain + env.transition_flat @ rv.v, atol=1e-10)
    np.testing.assert_allclose((pi * q).sum(axis=1), rv.v, atol=1e-10)
    assert rv.stationary @ rv.v == pytest.approx(0.0, abs=1e-12)
    assert np.abs(rv.v).max() > 1e-3  # not trivially zero
    # The centring makes V the literal sum of Eq. 2: Σ_t P_π^t (r_π − J) (P > 0 mixes geometrically).
    series, term = np.zeros(S), r_pi - rv.gain
    for _ in range(200):
        series += term
        term = p_pi @ term
    np.testing.assert_allclose(series, rv.v, atol=1e-10)


def test_truncated_q_consistency():
    env = RandomNetworkedMDP(seed=0)
    pols = random_policies(env, 8)
    rv = relative_values(env, pols)
    tq = truncated_q(env, pols)
    assert tq.shape == (10, 10, 2)
    for i in range(env.n_agents):
        np.testing.assert_allclose((pols[i] * tq[i]).sum(axis=1), rv.v, atol=1e-10)
    # Agents' truncated values differ: each averages out a different set of others.
    assert not np.allclose(tq[0], tq[1])


def test_truncated_q_brute_force():
    env = RandomNetworkedMDP(n_agents=3, n_states=4, n_actions=3, seed=2)
    pols = random_policies(env, 9)
    q = relative_values(env, pols).q
    tq = truncated_q(env, pols)
    expected = np.zeros((3, 4, 3))
    for i, s, a in itertools.product(range(3), range(4), itertools.product(range(3), repeat=3)):
        weight = np.prod([pols[j, s, a[j]] for j in range(3) if j != i])
        expected[i, s, a[i]] += weight * q[(s, *a)]
    np.testing.assert_allclose(tq, expected, atol=1e-12)


# --- communication graph ------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(8))
def test_random_connected_graph_low_connectivity(seed):
    graph = random_connected_graph(10, 0.2, seed=seed)
    assert sorted(graph.nodes) == list(range(10))
    assert nx.is_connected(graph)


def test_random_connected_graph_edge_cases():
    tree = random_connected_graph(12, 0.0, seed=0, max_tries=3)  # only the patch can connect it
    assert nx.is_connected(tree) and tree.number_of_edges() == 11
    assert random_connected_graph(6, 1.0, seed=0).number_of_edges() == 15
    assert random_connected_graph(1, 0.5, seed=0).number_of_nodes() == 1
    g1, g2 = random_connected_graph(10, 0.4, seed=5), random_connected_graph(10, 0.4, seed=5)
    assert sorted(g1.edges) == sorted(g2.edges)
    # Edge density tracks the connectivity parameter (dense draws are almost always connected).
    density = np.mean([nx.density(random_connected_graph(20, 0.5, seed=s)) for s in range(20)])
    assert density == pytest.approx(0.5, abs=0.05)
    with pytest.raises(ValueError):
        random_connected_graph(5, 1.5)


def test_render_ansi():
    env = RandomNetworkedMDP(n_agents=2, n_states=3, render_mode="ansi")
    env.reset(seed=0)
    _, rewards, _, _, _ = env.step({"agent_0": 0, "agent_1": 1})
    text = env.render()
    assert text == f"t=1 state={env.state()} team_reward={np.mean(list(rewards.values())):.3f}"
    with pytest.raises(ValueError):
        RandomNetworkedMDP(render_mode="rgb_array")
