"""The CACC platoon (:mod:`sb3_deco_envs.cacc`), its batched twin and the neighbourhood-reward wrappers.

The dynamics and rewards are checked against steps written out here from the published formulas (optimal-velocity
model, Chu et al., ICLR 2020), with plain Python floats and a per-vehicle loop, independent of the env's arrays.
"""

from __future__ import annotations

import math

import networkx as nx
import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from sb3_deco import DecoTeam, QDeco
from sb3_deco.common.vec_env.batched import BatchedJointEnv
from sb3_deco_envs import cacc
from sb3_deco_envs.cacc_vec import VectorCACC
from sb3_deco_envs.neighbourhood_reward import (
    BatchedNeighbourhoodReward,
    NeighbourhoodReward,
    neighbourhood_reward,
    neighbourhood_weights,
)

AGENTS = [f"vehicle_{i}" for i in range(8)]
# Published constants, written out again: h_s, h_g, v_max, dt, u range, h*, v*, a, b, G.
HS, HG, VMAX, DT, UMIN, UMAX, HSTAR, VSTAR, A, B, G = 5.0, 35.0, 30.0, 0.1, -2.5, 2.5, 20.0, 15.0, 1.0, 0.1, 1000.0
ALPHA_BETA = [(0.0, 0.0), (0.5, 0.0), (0.0, 0.5), (0.5, 0.5)]


def V(h: float) -> float:
    if h <= HS:
        return 0.0
    if h >= HG:
        return VMAX
    return VMAX / 2 * (1 - math.cos(math.pi * (h - HS) / (HG - HS)))


def reference_step(h, v, lead, lead_next, acts):
    """One OVM step, vehicle by vehicle, and the private rewards with the soft penalty."""
    v_next, u = [], []
    for i, a in enumerate(acts):
        alpha, beta = ALPHA_BETA[a]
        ahead = lead if i == 0 else v[i - 1]
        cmd = min(max(alpha * (V(h[i]) - v[i]) + beta * (ahead - v[i]), UMIN), UMAX)
        v_next.append(min(max(v[i] + cmd * DT, 0.0), VMAX))
        u.append((v_next[i] - v[i]) / DT)
    h_next = []
    for i in range(len(acts)):
        ahead, ahead_next = (lead, lead_next) if i == 0 else (v[i - 1], v_next[i - 1])
        h_next.append(h[i] + DT / 2 * (ahead + ahead_next - v[i] - v_next[i]))
    r = [
        -((h_next[i] - HSTAR) ** 2) - A * (v_next[i] - VSTAR) ** 2 - B * u[i] ** 2 - 5 * min(h_next[i] - 10, 0) ** 2
        for i in range(len(acts))
    ]
    return h_next, v_next, u, r


def features(h, v, u, ahead):
    return [
        (v - VSTAR) / VSTAR,
        min(max((ahead - v) / 5, -2), 2),
        min(max((V(h) - v) / 5, -2), 2),
        (h + (ahead - v) * DT - HSTAR) / HSTAR,
        u / UMAX,
    ]


def test_two_catchup_steps_match_the_hand_computation():
    env = cacc.catchup(random_init=False)
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(env.headways, [40.0] + [20.0] * 7)  # 2 h* ahead of vehicle 0, as published
    acts = [3, 1, 2, 0, 0, 0, 0, 0]
    # Step 1 by hand: vehicle 0 sees V(40) = v_max, commands 0.5 (30 - 15) = 7.5, clipped to 2.5 m/s²;
    # vehicle 1 sits at V(20) = 15 = v, so it keeps its speed; the headways integrate the speed differences.
    obs, rew, term, trunc, info = env.step(dict(zip(AGENTS, acts, strict=True)))
    np.testing.assert_allclose(env.speeds, [15.25] + [15.0] * 7, rtol=0, atol=1e-12)
    np.testing.assert_allclose(env.accels, [2.5] + [0.0] * 7, rtol=0, atol=1e-9)
    np.testing.assert_allclose(env.headways, [39.9875, 20.0125] + [20.0] * 6, rtol=0, atol=1e-12)
    assert rew["vehicle_0"] == pytest.approx(-(19.9875**2) - 0.25**2 - 0.1 * 2.5**2, abs=1e-9)  # -400.18765625
    assert rew["vehicle_1"] == pytest.approx(-(0.0125**2), abs=1e-12)
    assert [rew[a] for a in AGENTS[2:]] == [0.0] * 6
    # Observations: own features, then the vehicle ahead's, then behind's (zeros beyond the platoon).
    h, v, u = [39.9875, 20.0125] + [20.0] * 6, [15.25] + [15.0] * 7, [2.5] + [0.0] * 7
    rows = [features(h[i], v[i], u[i], 15.0 if i == 0 else v[i - 1]) for i in range(8)]
    np.testing.assert_allclose(obs["vehicle_0"], rows[0] + [0.0] * 5 + rows[1], atol=1e-6)
    np.testing.assert_allclose(obs["vehicle_1"], rows[1] + rows[0] + rows[2], atol=1e-6)
    np.testing.assert_allclose(obs["vehicle_7"], rows[7] + rows[6] + [0.0] * 5, atol=1e-6)
    assert obs["vehicle_0"][1] == pytest.approx(-0.05) and obs["vehicle_0"][3] == pytest.approx(0.998125)
    np.testing.assert_allclose(env.state(), np.concatenate([obs[a] for a in AGENTS]))
    assert info["vehicle_3"]["headway_error"] == pytest.approx((19.9875 + 0.0125) / 8)
    assert info["vehicle_3"]["speed_error"] == pytest.approx(0.25 / 8)
    assert info["vehicle_0"]["own_accel"] == pytest.approx(2.5)
    assert info["vehicle_1"]["own_headway_error"] == pytest.approx(0.0125)
    # Step 2 from the same formulas (vehicle 1 now in the cosine part of V).
    h_ref, v_ref, u_ref, r_ref = reference_step(h, v, 15.0, 15.0, acts)
    _, rew, *_ = env.step(dict(zip(AGENTS, acts, strict=True)))
    np.testing.assert_allclose(env.headways, h_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(env.speeds, v_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(env.accels, u_ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose([rew[a] for a in AGENTS], r_ref, rtol=1e-12, atol=1e-9)
    assert env.speeds[0] == pytest.approx(15.5) and 0 < env.accels[1] < 0.01


def test_slowdown_steps_soft_penalty_and_collision_hold():
    env = cacc.slowdown(random_init=False)
    env.reset(seed=0)
    lead = env.leader_speeds
    np.testing.assert_allclose(lead[:300], np.linspace(30.0, 15.0, 300))
    assert lead[0] == 30.0 and (lead[299:] == 15.0).all()
    h, v = [20.0] * 8, [30.0] * 8
    soft_seen = False
    for t in range(1000):  # every vehicle keeps its speed (alpha = beta = 0): the leader brakes into vehicle 0
        h_ref, v_ref, _, r_ref = reference_step(h, v, lead[t], lead[t + 1], [0] * 8)
        _, rew, term, trunc, info = env.step(dict.fromkeys(AGENTS, 0))
        if min(h_ref) < 1.0:
            break
        np.testing.assert_allclose(env.headways, h_ref, rtol=0, atol=1e-9)
        np.testing.assert_allclose([rew[a] for a in AGENTS], r_ref, rtol=1e-12, atol=1e-9)
        soft_seen |= h_ref[0] < 10.0
        assert info["vehicle_0"]["collision"] == 0.0
        h, v = h_ref, v_ref
    crash_step = t + 1
    assert soft_seen and 60 < crash_step < 120  # h_0 = 20 - 0.25 t², t in seconds: below 1 m near 8.7 s
    assert info["vehicle_5"]["collision"] == 1.0 and info["vehicle_5"]["collided"] == 1.0
    assert info["vehicle_0"]["test_reward"] == -8 * G
    assert set(rew.values()) == {-G} and not any(term.values()) and not any(trunc.values())
    frozen = env.headways
    steps = crash_step
    while env.agents:  # "hold": -G for every remaining step, the platoon frozen, to the 60 s end
        _, rew, term, trunc, info = env.step(dict.fromkeys(AGENTS, 3))
        steps += 1
        assert set(rew.values()) == {-G} and info["vehicle_0"]["collision"] == 0.0
        assert info["vehicle_0"]["collided"] == 1.0
    np.testing.assert_array_equal(env.headways, frozen)
    assert steps == 600 and all(trunc.values()) and not any(term.values())


@pytest.mark.parametrize(("mode", "end"), [("published", 120), ("terminate", None)])
def test_collision_modes_end_the_episode(mode, end):
    env = cacc.slowdown(random_init=False, on_collision=mode, soft_penalty=False, reward_scale=0.5)
    env.reset(seed=0)
    crash = None
    while env.agents:
        _, rew, term, trunc, info = env.step(dict.fromkeys(AGENTS, 0))
        if info["vehicle_0"]["collision"]:
            crash = env.t
        if crash is not None:
            assert set(rew.values()) == {-0.5 * G}  # scaled; infos are not
            assert info["vehicle_0"]["test_reward"] == -8 * G
    assert crash is not None and all(term.values()) and not any(trunc.values())
    assert env.t == (crash if end is None else end)  # the next multiple of 60 steps, as the published code


def test_episode_length_and_no_collision_under_the_full_ovm():
    for scenario in cacc.SCENARIOS:
        env = cacc.parallel_env(scenario=scenario)
        env.reset(seed=3)
        steps, crashes = 0, 0.0
        while env.agents:
            _, rew, term, trunc, info = env.step(dict.fromkeys(AGENTS, 3))
            steps += 1
            crashes += info["vehicle_0"]["collision"]
            assert all(trunc.values()) == (steps == 600) and not any(term.values())
        assert steps == 600 and crashes == 0 and env.agents == []
        with pytest.raises(RuntimeError, match="reset"):
            env.step(dict.fromkeys(AGENTS, 0))


def test_initial_conditions_are_seeded():
    for seed in range(4):
        env = cacc.catchup()
        env.reset(seed=seed)
        u = np.random.default_rng(seed).random()
        assert env.headways[0] == pytest.approx(20 * (1.5 + u)) and 30 <= env.headways[0] < 50
        assert (env.headways[1:] == 20).all() and (env.speeds == 15).all() and (env.leader_speeds == 15).all()
        env = cacc.slowdown()
        env.reset(seed=seed)
        v0 = env.speeds[0]
        assert v0 == pytest.approx(15 * (1.5 + u)) and (env.speeds == v0).all() and (env.headways == 20).all()
        lead = env.leader_speeds
        assert lead[0] == v0 and lead[299] == pytest.approx(15) and (lead[300:] == 15).all()
        np.testing.assert_allclose(np.diff(lead[:300]), (15 - v0) / 299)
    env = cacc.catchup()
    first = env.reset(seed=7)[0]["vehicle_0"]
    assert not np.array_equal(env.reset()[0]["vehicle_0"], first)  # unseeded resets continue the generator
    np.testing.assert_array_equal(env.reset(seed=7)[0]["vehicle_0"], first)


def test_observation_normalisation_clips_as_published():
    h, v, u = np.array([3.0, 12.0, 50.0]), np.array([30.0, 10.0, 24.0]), np.array([-2.5, 1.0, 0.5])
    got = cacc.vehicle_features(h, v, u, np.asarray(5.0), cacc.CACCConfig())
    ahead = [5.0, 30.0, 10.0]  # speed differences of -25, +20 and -14 m/s: clipped to -2, +2, -2
    np.testing.assert_allclose(got, [features(h[i], v[i], u[i], ahead[i]) for i in range(3)], rtol=1e-12)
    assert got[:, 1].tolist() == [-2.0, 2.0, -2.0] and got[0, 2] == -2.0  # V(3) = 0: (0 - 30) / 5 clipped too
    env = cacc.slowdown(random_init=False)
    obs, _ = env.reset(seed=0)
    assert obs["vehicle_4"][2] == -2.0  # V(20) - 30 = -15 m/s


def test_graph_observation_sizes_and_bad_input():
    assert sorted(cacc.cacc_graph(8).edges) == sorted(nx.path_graph(8).edges)
    two = cacc.cacc_graph(8, hops=2)
    assert two.number_of_edges() == 13 and two.has_edge(0, 2) and not two.has_edge(0, 3)
    env = cacc.catchup(hops=2)
    assert sorted(env.graph.edges) == sorted(two.edges) and env.observation_space("vehicle_0").shape == (25,)
    assert cacc.catchup(observe_neighbours=False).observation_space("vehicle_3").shape == (5,)
    assert env.state_space.shape == (8 * 25,) and env.action_space("vehicle_0").n == 4
    with pytest.raises(ValueError, match="scenario"):
        cacc.parallel_env(scenario="merge")
    with pytest.raises(ValueError, match="on_collision"):
        cacc.catchup(on_collision="ignore")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="actions must lie"):
        env.step(dict.fromkeys(AGENTS, 4))
    image = cacc.catchup(render_mode="rgb_array")
    image.reset(seed=0)
    frame = image.render()
    assert frame is not None and frame.ndim == 3 and frame.shape[2] == 3


def test_pettingzoo_api():
    for scenario in cacc.SCENARIOS:
        parallel_api_test(cacc.parallel_env(scenario=scenario), num_cycles=100)
    parallel_api_test(NeighbourhoodReward(cacc.catchup(), cacc.cacc_graph(8), 0.8), num_cycles=50)


@pytest.mark.parametrize(
    ("scenario", "mode", "choices"), [("catchup", "hold", [0, 1, 1, 2, 3]), ("slowdown", "published", [0, 0, 2])]
)
def test_batched_env_equals_the_parallel_env_step_by_step(scenario, mode, choices):
    # The same elementwise operations in the same order: compared exactly. Episodes of 20 s (200 steps), and
    # actions that crash now and then, so that the run crosses truncations, collisions and terminations.
    n_envs, config = 2, {"episode_seconds": 20.0}
    vec = VectorCACC(num_envs=n_envs, scenario=scenario, on_collision=mode, config=config)
    refs = [vec.make_parallel_env() for _ in range(n_envs)]
    obs, _ = vec.reset(seed=11)
    ref_obs = [ref.reset(seed=11 + k)[0] for k, ref in enumerate(refs)]
    for k in range(n_envs):
        for a in AGENTS:
            np.testing.assert_array_equal(obs[a][k], ref_obs[k][a])
    rng = np.random.default_rng(0)
    ends = crashes = 0
    for _ in range(450):
        acts = {a: rng.choice(choices, n_envs) for a in AGENTS}
        obs, rew, term, trunc, info = vec.step(acts)
        for k, ref in enumerate(refs):
            r_obs, r_rew, r_term, r_trunc, r_info = ref.step({a: int(acts[a][k]) for a in AGENTS})
            done = bool(info["done"][k])
            for i, a in enumerate(AGENTS):
                assert (rew[a][k], term[a][k], trunc[a][k]) == (r_rew[a], r_term[a], r_trunc[a])
                np.testing.assert_array_equal((info["final_obs"] if done else obs)[a][k], r_obs[a])
                for key, value in r_info[a].items():
                    assert (info[key][k, i] if key.startswith("own_") else info[key][k]) == value, key
            crashes += int(info["collision"][k])
            if done:
                ends += 1
                r_obs, _ = ref.reset()
                for a in AGENTS:
                    np.testing.assert_array_equal(obs[a][k], r_obs[a])
    assert ends >= 2 * n_envs and crashes >= 1  # the run crossed episode ends and collisions


def test_neighbourhood_weights_and_rewards():
    path = nx.path_graph(4)
    np.testing.assert_allclose(
        neighbourhood_weights(path, ["a", "b", "c", "d"], 0.5),
        [[1, 0.5, 0, 0], [0.5, 1, 0.5, 0], [0, 0.5, 1, 0.5], [0, 0, 0.5, 1]],
    )
    whole = neighbourhood_weights(path, ["a", "b", "c", "d"], 0.5, max_distance=None)
    assert whole[0, 3] == 0.125 and whole[3, 1] == 0.25
    with pytest.raises(ValueError, match="alpha"):
        neighbourhood_weights(path, ["a", "b", "c", "d"], 1.5)
    raw, wrapped = cacc.catchup(), NeighbourhoodReward(cacc.catchup(), cacc.cacc_graph(8), 0.8)
    raw.reset(seed=1)
    wrapped.reset(seed=1)
    acts = dict(zip(AGENTS, [3, 1, 2, 0, 3, 1, 2, 0], strict=True))
    _, r, *_ = raw.step(acts)
    _, m, _, _, info = wrapped.step(acts)
    assert m["vehicle_0"] == pytest.approx(r["vehicle_0"] + 0.8 * r["vehicle_1"])
    assert m["vehicle_4"] == pytest.approx(r["vehicle_4"] + 0.8 * (r["vehicle_3"] + r["vehicle_5"]))
    assert info["vehicle_2"]["private_reward"] == r["vehicle_2"]
    assert info["vehicle_2"]["team_reward"] == pytest.approx(np.mean(list(r.values())))
    vec = neighbourhood_reward(VectorCACC(num_envs=2), cacc.cacc_graph(8), 0.8)
    assert isinstance(vec, BatchedNeighbourhoodReward) and vec.num_envs == 2
    vec.reset(seed=1)
    _, vm, _, _, vinfo = vec.step({a: np.full(2, acts[a]) for a in AGENTS})
    assert vm["vehicle_4"][0] == m["vehicle_4"]
    assert vinfo["team_reward"][0] == info["vehicle_0"]["team_reward"]
    assert isinstance(vec.make_parallel_env(), NeighbourhoodReward)


def test_a_few_training_steps_save_load_predict(tmp_path):
    graph = cacc.cacc_graph(8)
    team = DecoTeam(QDeco, lambda: cacc.parallel_env(scenario="catchup"), graph, n_envs=2, n_steps=32, seed=0)
    team.learn(256)
    assert team.num_timesteps == 256
    team.save(str(tmp_path / "team"))
    loaded = DecoTeam.load(str(tmp_path / "team"), env=lambda: cacc.parallel_env(scenario="catchup"))
    obs, _ = cacc.catchup().reset(seed=0)
    a1, _ = team.predict(obs, deterministic=True)
    a2, _ = loaded.predict(obs, deterministic=True)
    assert a1.keys() == set(AGENTS) and all(int(a1[a]) == int(a2[a]) and 0 <= int(a1[a]) < 4 for a in AGENTS)
    # The batched twin trains through the library's batched joint env.
    batched = DecoTeam(QDeco, VectorCACC(num_envs=2), graph, n_envs=2, n_steps=16, seed=0)
    assert isinstance(batched.joint_env, BatchedJointEnv)
    batched.learn(32)
    assert batched.num_timesteps == 32
