"""Deco agents on the random networked MDP (paper Sec. 5.1): the average-reward objective end to end."""

import numpy as np
import pytest
import torch as th

from sb3_deco import DecoTeam, QDeco, VDeco
from sb3_deco_envs import random_mdp
from sb3_deco_envs import random_mdp_exact as mdp_exact


@pytest.mark.parametrize("algo", [QDeco, VDeco])
def test_consensus_mu_tracks_the_exact_average_reward(algo):
    env_kwargs = dict(n_agents=6, n_states=5, seed=0)
    graph = random_mdp.random_connected_graph(6, 0.4, seed=1)
    team = DecoTeam(
        algo,
        lambda: random_mdp.parallel_env(**env_kwargs),
        graph,
        n_envs=4,
        seed=0,
        objective="average",
        n_steps=50,
        n_epochs=0,  # a fixed policy: μ must converge to its J(π)
        mu_learning_rate=0.1,
        estimator_kwargs={"net_arch": []},
        consensus={"rounds": 3},
    )
    team.learn(200 * 50)  # 50 rollouts: the error is then about a third of the tolerance
    env = random_mdp.parallel_env(**env_kwargs)
    states = th.arange(env.n_states)
    with th.no_grad():
        policies = [m.policy.action_probabilities(states).numpy().astype(np.float64) for m in team.models.values()]
    for p in policies:
        p /= p.sum(axis=1, keepdims=True)
    exact = mdp_exact.average_reward(env, policies)
    mus = np.array([m.mu for m in team.models.values()])
    # Every agent's μ^i estimates the *team's* average reward, though each saw only its own reward.
    np.testing.assert_allclose(mus, exact, rtol=0.03)
    own = [mdp_exact.agent_average_rewards(env, policies)[i] for i in range(6)]
    assert np.ptp(own) > 0.1, "the agents' own average rewards differ, so consensus did the work"
    assert team.models["agent_0"].rollout_buffer.gamma == 1.0
