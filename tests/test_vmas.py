"""VMAS scenarios as batched envs (issue 9): a team trains, saves and loads on them."""

import networkx as nx
import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from envs.vmas_env import VmasEnv, VmasParallelEnv
from sb3_deco import DecoTeam, QDeco, VDeco

SMALL = dict(n_steps=16, batch_size=32, n_epochs=2, estimator_batch_size=32, seed=0)


@pytest.mark.parametrize(("scenario", "continuous", "algo"), [("balance", True, VDeco), ("navigation", False, QDeco)])
def test_a_team_trains_saves_and_loads_on_vmas(scenario, continuous, algo, tmp_path):
    env = VmasEnv(scenario, num_envs=4, max_steps=20, continuous_actions=continuous)
    n = len(env.possible_agents)
    team = DecoTeam(algo, env, nx.cycle_graph(n), **SMALL).learn(256)
    assert team.num_timesteps == 256 and team.ep_info_buffer, "episodes of 20 steps ended and were reset"
    team.save(str(tmp_path / "t"))
    loaded = DecoTeam.load(
        str(tmp_path / "t"), env=VmasEnv(scenario, num_envs=4, max_steps=20, continuous_actions=continuous)
    )
    probe = env.make_parallel_env()
    obs, _ = probe.reset(seed=0)
    a, _ = team.predict(obs, deterministic=True)
    b, _ = loaded.predict(obs, deterministic=True)
    for agent in obs:
        np.testing.assert_array_equal(a[agent], b[agent])
        assert probe.action_space(agent).contains(np.asarray(a[agent], dtype=probe.action_space(agent).dtype))
    mean, _ = loaded.evaluate(2, seed=0)  # on the one-copy ParallelEnv twin
    assert np.isfinite(mean)


def test_the_batched_vmas_env_resets_ended_copies_and_keeps_their_final_observations():
    env = VmasEnv("balance", num_envs=3, max_steps=5)
    obs, _ = env.reset(seed=1)
    rng = np.random.default_rng(0)
    for _ in range(5):
        actions = {a: rng.uniform(-1, 1, (3, 2)).astype(np.float32) for a in env.agents}
        obs, rewards, term, trunc, infos = env.step(actions)
        assert all(r.shape == (3,) for r in rewards.values())
    assert all(trunc[a].all() for a in env.agents), "every copy is truncated at max_steps"
    assert set(infos["final_obs"]) == set(env.agents) and infos["final_obs"]["agent_0"].shape == (3, 16)
    assert not np.allclose(infos["final_obs"]["agent_0"], obs["agent_0"]), "the returned obs are the reset ones"


def test_the_one_copy_twin_passes_the_pettingzoo_api_test():
    parallel_api_test(VmasParallelEnv("navigation", max_steps=10, continuous_actions=False), num_cycles=25)
