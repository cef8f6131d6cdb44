"""The factored networked MDP and the κ-hop estimator: sizes that do not grow with N."""

import itertools

import networkx as nx
import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from sb3_deco import DecoTeam, QDeco, VDeco
from sb3_deco_envs.factored_mdp import FactoredNetworkedMDP

TRAIN = {"n_steps": 16, "batch_size": 16, "n_epochs": 1}


def test_parallel_api_and_seeding():
    parallel_api_test(FactoredNetworkedMDP(n_agents=5, max_steps=20), num_cycles=30)
    runs = []
    for _ in range(2):
        env = FactoredNetworkedMDP(n_agents=5, seed=3, max_steps=10)
        obs, _ = env.reset(seed=7)
        trace = [int(obs["agent_0"])]
        for t in range(10):
            obs, rew, *_ = env.step({a: (t + i) % 2 for i, a in enumerate(env.possible_agents)})
            trace += [int(obs["agent_0"]), *rew.values()]
        runs.append(trace)
    assert runs[0] == runs[1]


def test_rewards_and_transitions_follow_the_factored_formulas():
    env = FactoredNetworkedMDP(n_agents=4, n_states=3, n_actions=3, edges=[(0, 1), (1, 2), (2, 0), (2, 3)], seed=1)
    pairs = list(zip(env._pair_i.tolist(), env._pair_j.tolist(), strict=True))
    for s, joint in itertools.product(range(3), itertools.product(range(3), repeat=4)):
        a = np.array(joint)
        want = []
        for i in range(4):
            nbrs = [(k, j) for k, (p, j) in enumerate(pairs) if p == i]
            coupled = np.mean([env.pair_reward[k, s, a[i], a[j]] for k, j in nbrs])
            want.append(env.own_reward[i, s, a[i]] + coupled)
        np.testing.assert_allclose(env.mean_rewards(s, a), want, rtol=1e-12)
        logits = sum(env.transition_logits[i, s, a[i]] for i in range(4)) / 2.0
        np.testing.assert_allclose(env.transition_probabilities(s, a), np.exp(logits) / np.exp(logits).sum())
    # A neighbour's action changes agent 3's reward; a non-neighbour's does not.
    base = np.zeros(4, dtype=np.int64)
    other = base.copy()
    other[0] = 1
    assert env.mean_rewards(0, base)[3] == env.mean_rewards(0, other)[3]
    other[2] = 1
    assert env.mean_rewards(0, base)[3] != env.mean_rewards(0, other)[3]


def test_tables_grow_linearly_and_a_hundred_agents_step():
    sizes = {}
    for n in (10, 100):
        env = FactoredNetworkedMDP(n_agents=n, max_steps=5)
        sizes[n] = env.transition_logits.size + env.own_reward.size + env.pair_reward.size
        env.reset(seed=0)
        obs, rew, term, trunc, info = env.step(dict.fromkeys(env.possible_agents, 1))
        assert len(rew) == n and env.observation_space("agent_0").n == 10
    assert sizes[100] == 10 * sizes[10]
    with pytest.raises(ValueError, match="one action for each"):
        env.reset()
        env.step({"agent_0": 0})


@pytest.mark.parametrize(("kappa", "want"), [(1, [1, 5]), (2, [1, 2, 4, 5])])
def test_kappa_hop_estimators_read_own_and_pooled_neighbour_actions(kappa, want, tmp_path):
    make = lambda: FactoredNetworkedMDP(n_agents=6, n_actions=3, max_steps=8)  # noqa: E731
    team = DecoTeam(QDeco, make, nx.cycle_graph(6), seed=0, config={"estimator_kappa": kappa}, **TRAIN)
    model = team.models["agent_0"]
    assert model.estimator_config.neighbours == want
    assert model.reward_estimator.input_dim == 10 + 2 * 3  # one-hot state, own action, mean of the neighbours'
    team.learn(32)
    buf = model.rollout_buffer
    joint = buf.flat("joint_actions")
    blocks = joint.reshape(len(joint), 6, 3)
    expected = np.concatenate([buf.flat("states"), blocks[:, 0], blocks[:, want].mean(axis=1)], axis=1)
    np.testing.assert_allclose(model._estimator_inputs().numpy(), expected, rtol=0, atol=1e-7)
    # Every agent's estimator has the same size, so consensus mixes like with like; it saves and loads.
    assert len({m.consensus_vector().numel() for m in team.models.values()}) == 1
    team.save(str(tmp_path / "team"))
    loaded = DecoTeam.load(str(tmp_path / "team"), env=make, safe=True)
    assert loaded.models["agent_3"].estimator_config.neighbours == sorted((3 + d) % 6 for d in want)
    x = np.zeros((2, 10), dtype=np.float32)
    a = np.eye(18, dtype=np.float32)[:2]
    np.testing.assert_array_equal(
        loaded.models["agent_3"].predict_team_reward(x, a), team.models["agent_3"].predict_team_reward(x, a)
    )


def test_kappa_is_checked():
    make = lambda: FactoredNetworkedMDP(n_agents=4)  # noqa: E731
    with pytest.raises(ValueError, match="estimator_kappa must be"):
        DecoTeam(VDeco, make, nx.cycle_graph(4), config={"estimator_kappa": -1}, **TRAIN)
    with pytest.raises(ValueError, match="needs the 'mlp' estimator"):
        DecoTeam(
            QDeco, make, nx.cycle_graph(4), config={"estimator_kappa": 1}, estimator_kwargs={"architecture": "pooled"}
        )
