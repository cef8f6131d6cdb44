"""VMAS scenarios as batched envs: a team trains, saves and loads on them, with copies that end apart."""

import networkx as nx
import numpy as np
import pytest
import torch as th
from pettingzoo.test import parallel_api_test

from sb3_deco import DecoTeam, QDeco, VDeco
from sb3_deco.cli import main
from sb3_deco.common.vec_env.batched import BatchedJointEnv
from sb3_deco_envs.vmas_env import VmasEnv, VmasParallelEnv
from tests.test_spread_vec import assert_final_observation_contract

#: The scenarios a VMAS user tries first (``simple_spread`` is VMAS's port of MPE's Spread).
SCENARIOS = ["balance", "navigation", "transport", "wheel", "simple_spread"]

SMALL = dict(n_steps=16, batch_size=32, n_epochs=2, estimator_batch_size=32, seed=0)


# VMAS steps with torch: on one thread, as the team's learn() runs (several crawl on a busy 2-core machine).
pytestmark = pytest.mark.usefixtures("one_torch_thread")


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
    assert all(r.shape == (3,) for r in rewards.values())
    assert not np.allclose(infos["final_obs"]["agent_0"], obs["agent_0"]), "the returned obs are the reset ones"


def test_the_one_copy_twin_passes_the_pettingzoo_api_test():
    parallel_api_test(VmasParallelEnv("navigation", max_steps=10, continuous_actions=False), num_cycles=25)


def test_copies_that_end_at_different_steps_train():
    """balance at its defaults: a package falls in one copy while the others go on (it crashed the team)."""
    env = VmasEnv("balance", num_envs=8, max_steps=100)
    team = DecoTeam(VDeco, env, nx.cycle_graph(3), **{**SMALL, "n_steps": 32}).learn(1024)
    lengths = {e["l"] for e in team.ep_info_buffer}
    assert team.num_timesteps == 1024 and len(lengths) > 1 and min(lengths) < 100, "episodes ended at different steps"


def test_the_batched_vmas_env_follows_the_final_observation_contract():
    """Next to VMAS's own batch stepped with the same actions and never reset, as for VectorSpread."""
    rng = np.random.default_rng(0)
    actions = [{f"agent_{i}": rng.uniform(-1, 1, (8, 2)).astype(np.float32) for i in range(3)} for _ in range(100)]
    twin = VmasEnv("balance", num_envs=8, max_steps=100)
    twin.reset(seed=3)
    reference = []
    for act in actions:  # VMAS's raw step: no reset, so every copy's own trajectory
        obs = twin._env.step([th.as_tensor(act[a]) for a in twin.agents])[0]
        reference.append({a: o.numpy() for a, o in zip(twin.agents, obs, strict=True)})
    joint = BatchedJointEnv(VmasEnv("balance", num_envs=8, max_steps=100))
    joint.seed(3)
    joint.reset()
    assert assert_final_observation_contract(joint, actions, reference) >= 1, "some copies ended while others went on"


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_copy_k_starts_as_a_one_copy_env_reset_with_seed_plus_k(scenario):
    env = VmasEnv(scenario, num_envs=3)
    obs, _ = env.reset(seed=7)
    one = VmasParallelEnv(scenario)
    for k in range(3):
        first, _ = one.reset(seed=7 + k)
        for agent in env.possible_agents:
            np.testing.assert_array_equal(obs[agent][k], first[agent])
    again, _ = env.reset(seed=7)
    assert all(np.array_equal(again[a], obs[a]) for a in obs), "the same seed gives the same start"


def test_a_vmas_team_renders_to_a_gif_through_the_command_line(tmp_path):
    """VMAS draws headless (EGL) where no display is set; the CLI writes its frames into a GIF."""
    from PIL import Image

    args = [
        "train",
        "--algo",
        "vdeco",
        "--env",
        "sb3_deco_envs.vmas_env:VmasParallelEnv",
        "--env-kwargs",
        "scenario:balance",
    ]
    args += ["max_steps:10", "--timesteps", "32", "-f", str(tmp_path), "--save-freq", "32", "--verbose", "0"]
    assert main([*args, "-params", "n_steps:16", "batch_size:16", "n_epochs:1"]) == 0
    (run,) = tmp_path.iterdir()
    gif = tmp_path / "episode.gif"
    assert main(["render", str(run), "--out", str(gif), "--max-steps", "5"]) == 0
    with Image.open(gif) as image:
        assert image.n_frames == 6  # the reset frame and 5 steps
        assert len(np.unique(np.asarray(image.convert("RGB")).reshape(-1, 3), axis=0)) > 2, "something is drawn"
