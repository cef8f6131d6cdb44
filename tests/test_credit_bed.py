"""The credit-assignment bed: its rewards, its exact advantage and its exact values, each against brute force."""

import itertools

import networkx as nx
import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from sb3_deco import DecoTeam, QDeco
from sb3_deco_envs.credit_bed import CreditBed


@pytest.mark.parametrize("action_type", ["discrete", "box"])
@pytest.mark.parametrize("coupling", ["own", "neighbour"])
@pytest.mark.parametrize("horizon", [1, 4])
def test_parallel_api(action_type, coupling, horizon):
    parallel_api_test(CreditBed(n_agents=3, action_type=action_type, coupling=coupling, horizon=horizon), 20)


def test_rewards_follow_the_formula():
    env = CreditBed(n_agents=3, n_states=2, n_actions=3, coupling="neighbour", coupling_weight=0.5, seed=4)
    local, joint = np.array([1, 0, 1]), np.array([2, 0, 1])
    want = [
        env.state_value[i, local[i]]
        + env.own_table[i, local[i], joint[i]]
        + 0.5 * env.neighbour_table[i, local[i], joint[(i + 1) % 3]]
        for i in range(3)
    ]
    np.testing.assert_allclose(env.rewards(local, joint), want, rtol=1e-12)
    box = CreditBed(n_agents=2, action_type="box", seed=1)
    a = np.array([0.3, -2.0])  # the second is clipped to the bound
    want = [box.state_value[i, 0] + 1 - (min(max(a[i], -1), 1) - box.own_target[i, 0]) ** 2 for i in range(2)]
    np.testing.assert_allclose(box.rewards(np.array([0, 0]), a), want, rtol=1e-12)


def _policies(env, rng):
    """Random local policies ``(N, S, A)``."""
    return rng.dirichlet(np.ones(env.n_actions), size=(env.n_agents, env.n_states))


@pytest.mark.parametrize("coupling", ["own", "neighbour"])
def test_exact_advantage_is_eq5_with_the_brute_force_truncated_q(coupling):
    """``Q̃^i(s, b) = E_{a^{-i} ~ π^{-i}} r̄(s, (b, a^{-i}))`` over every joint action, then Eq. 5."""
    env = CreditBed(n_agents=3, n_states=2, n_actions=3, coupling=coupling, seed=2)
    pi = _policies(env, np.random.default_rng(0))
    for local in itertools.product(range(2), repeat=3):
        s = np.array(local)
        for i in range(3):
            q = np.zeros(3)
            for joint in itertools.product(range(3), repeat=3):
                weight = np.prod([pi[j, s[j], joint[j]] for j in range(3) if j != i])
                q[joint[i]] += weight * env.rewards(s, np.array(joint)).mean()
            want = q - pi[i, s[i]] @ q
            g = np.array([env.own_terms(i, s[None], np.array([b]))[0] for b in range(3)])
            np.testing.assert_allclose((g - pi[i, s[i]] @ g) / 3, want, atol=1e-12)


def test_expected_team_reward_matches_an_independent_average():
    """The stationary expectation against an average over the stationary law and every action, written out."""
    env = CreditBed(n_agents=3, n_states=3, n_actions=2, coupling="neighbour", seed=5)
    pi = _policies(env, np.random.default_rng(1))
    total = 0.0
    for local in itertools.product(range(3), repeat=3):
        p_state = np.prod([env.stationary[j, local[j]] for j in range(3)])
        for joint in itertools.product(range(2), repeat=3):
            p = p_state * np.prod([pi[j, local[j], joint[j]] for j in range(3)])
            total += p * env.rewards(np.array(local), np.array(joint)).mean()
    assert env.expected_team_reward(lambda i, s, actions: pi[i, s]) == pytest.approx(total, rel=1e-12)
    np.testing.assert_allclose(env.stationary[0] @ env.transitions[0], env.stationary[0], atol=1e-12)


def test_best_team_reward_is_the_best_local_policy():
    env = CreditBed(n_agents=2, n_states=2, n_actions=2, coupling="neighbour", seed=3)
    deterministic = list(itertools.product(range(2), repeat=2))  # an action per local state
    best = max(
        env.expected_team_reward(lambda i, s, actions, c=choice: np.eye(2)[c[i][s]])
        for choice in itertools.product(deterministic, repeat=2)
    )
    assert env.best_team_reward() == pytest.approx(best, rel=1e-12)
    assert env.random_team_reward() < best


def test_box_values_match_monte_carlo():
    env = CreditBed(n_agents=3, action_type="box", coupling="neighbour", horizon=3, seed=0)
    env.reset(seed=0)
    rewards = []
    for _ in range(3000):
        if not env.agents:
            env.reset()
        _, _, _, _, infos = env.step({a: env.action_space(a).sample() for a in env.agents})
        rewards.append(infos["agent_0"]["team_reward"])
    se = np.std(rewards) / np.sqrt(len(rewards))
    assert abs(np.mean(rewards) - env.random_team_reward()) < 4 * se
    # The optimum of a quadratic: no action on a fine grid does better in any state.
    grid = np.linspace(-1, 1, 401)
    for i in range(3):
        for s in range(env.n_states):
            best = env._best_actions(i, s)
            g = lambda a, i=i, s=s: env._term("own", np.full(len(a), i), np.full(len(a), s), a)  # noqa: E731
            assert (g(best) + env.expected_neighbour_term(i, best))[0] >= np.max(
                g(grid) + env.expected_neighbour_term(i, grid)
            ) - 1e-9


def test_q_deco_trains_and_acts_on_the_bed():
    make = lambda: CreditBed(n_agents=3, horizon=2)  # noqa: E731
    team = DecoTeam(QDeco, make, nx.cycle_graph(3), seed=0, n_steps=16, batch_size=16, n_epochs=1)
    team.learn(32)
    obs, _ = make().reset(seed=0)
    actions, _ = team.predict(obs)
    assert set(actions) == set(obs) and all(0 <= int(a) < 4 for a in actions.values())


def test_bad_arguments_are_refused():
    for kwargs, match in (
        ({"n_agents": 1}, "n_agents"),
        ({"horizon": 0}, "horizon"),
        ({"action_type": "beta"}, "action_type"),
        ({"coupling": "all"}, "coupling"),
        ({"noise": float("nan")}, "noise"),
    ):
        with pytest.raises(ValueError, match=match):
            CreditBed(**kwargs)
