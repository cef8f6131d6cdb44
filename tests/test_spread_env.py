"""Tests for :mod:`sb3_deco_envs.spread`: PettingZoo API, reward modes against mpe2 and hand-computed values, infos."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

from sb3_deco_envs.spread import REWARD_MODES, PrivateSpread, parallel_env
from sb3_deco_envs.spread import mpe_spread as simple_spread_v3

MODES = list(REWARD_MODES)


def _random_actions(env: PrivateSpread, rng: np.random.Generator) -> dict:
    return {agent: int(rng.integers(env.action_space(agent).n)) for agent in env.agents}


def _positions(env: PrivateSpread) -> tuple[np.ndarray, np.ndarray]:
    agents = np.array([a.state.p_pos for a in env.world.agents])
    landmarks = np.array([lm.state.p_pos for lm in env.world.landmarks])
    return agents, landmarks


def _reference_terms(env: PrivateSpread) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Independent recomputation from the world: per-landmark min distance, per-agent min distance and
    per-agent collision count (other agents within 0.15 + 0.15)."""
    agents, landmarks = _positions(env)
    dist = np.linalg.norm(landmarks[:, None, :] - agents[None, :, :], axis=-1)  # [landmark, agent]
    pair = np.linalg.norm(agents[:, None, :] - agents[None, :, :], axis=-1)
    coll = (pair < 0.3).sum(axis=1) - 1  # minus the agent itself
    return dist.min(axis=1), dist.min(axis=0), coll


@pytest.mark.parametrize("mode", MODES)
def test_parallel_api(mode: str) -> None:
    parallel_api_test(parallel_env(reward_mode=mode))


def test_parallel_api_continuous() -> None:
    env = parallel_env(continuous_actions=True)
    assert env.action_space("agent_0").shape == (5,)
    parallel_api_test(env)


@pytest.mark.parametrize("continuous", [False, True])
@pytest.mark.parametrize("mode", MODES)
def test_parallel_seed(mode: str, continuous: bool) -> None:
    parallel_seed_test(lambda: parallel_env(reward_mode=mode, continuous_actions=continuous))


def test_defaults_spaces_and_state() -> None:
    env = parallel_env()
    assert env.possible_agents == [f"agent_{i}" for i in range(4)]
    assert env.max_cycles == 30 and env.reward_mode == "private" and env.local_ratio == 0.5
    assert PrivateSpread.state_is_concat_obs is True
    assert env.observation_space("agent_0").shape == (24,)
    assert env.state_space.shape == (96,)
    obs, infos = env.reset(seed=3)
    assert set(infos) == set(env.possible_agents)
    np.testing.assert_array_equal(env.state(), np.concatenate([obs[a] for a in env.possible_agents]))
    rng = np.random.default_rng(0)
    steps = 0
    while env.agents:
        obs, rewards, _, truncations, _ = env.step(_random_actions(env, rng))
        steps += 1
        assert env.state().shape == (96,)
        np.testing.assert_array_equal(env.state(), np.concatenate([obs[a] for a in env.possible_agents]))
        assert all(type(r) is float for r in rewards.values())
    assert steps == 30 and all(truncations.values())


def test_private_mean_equals_shared_and_matches_mpe2() -> None:
    """Same seeds and actions in mpe2 itself and in the three modes; >= 500 steps per seed."""
    total_collisions = 0
    for seed in (0, 1):
        envs = {mode: parallel_env(reward_mode=mode) for mode in MODES}
        ref = simple_spread_v3.parallel_env(N=4, local_ratio=0.5, max_cycles=30)
        rng = np.random.default_rng(seed)
        steps, episode = 0, 0
        while steps < 500:
            for env in [*envs.values(), ref]:
                env.reset(seed=1000 * seed + episode)
            episode += 1
            while ref.agents:
                actions = _random_actions(envs["shared"], rng)
                _, ref_rew, _, _, _ = ref.step(actions)
                out = {mode: env.step(actions) for mode, env in envs.items()}
                steps += 1
                ref_rew = {a: float(r) for a, r in ref_rew.items()}
                shared, private, nearest = (out[m][1] for m in ("shared", "private", "nearest"))
                assert shared == ref_rew
                mean_shared = np.mean(list(shared.values()))
                assert abs(np.mean(list(private.values())) - mean_shared) < 1e-9
                # A private reward is about one landmark, so the agents' rewards differ.
                assert np.ptp(list(private.values())) > 1e-6
                assert any(abs(nearest[a] - shared[a]) > 1e-6 for a in shared)
                for mode in MODES:
                    for info in out[mode][4].values():
                        assert abs(info["team_reward"] - mean_shared) < 1e-12

                # Exact formulas, recomputed from the post-step world.
                lm_min, ag_min, coll = _reference_terms(envs["private"])
                total_collisions += int(coll.sum())
                for i, agent in enumerate(envs["private"].possible_agents):
                    assert private[agent] == pytest.approx(-4 * 0.5 * lm_min[i] - 0.5 * coll[i], abs=1e-12)
                    assert nearest[agent] == pytest.approx(-ag_min[i] - coll[i], abs=1e-12)
                    assert shared[agent] == pytest.approx(-0.5 * lm_min.sum() - 0.5 * coll[i], abs=1e-12)
                info = out["private"][4]["agent_0"]
                assert info["collisions"] == coll.sum() // 2
                assert info["occupied_landmarks"] == int((lm_min < 0.1).sum())
    # The collision terms above were exercised, not vacuously zero.
    assert total_collisions > 0


def _crafted_step(mode: str) -> tuple[dict, dict]:
    """Landmarks at the corners; agents 0, 2, 3 on landmarks 0, 2, 3 and agent 1 at 0.2 from agent 0.

    With zero velocities and no-op actions nobody moves this step, so, with lr = 0.5:
    landmark minima (0, 1.4, 0, 0), collisions per agent (1, 1, 0, 0), G = -1.4.
    """
    env = parallel_env(reward_mode=mode)
    env.reset(seed=0)
    corners = np.array([[-0.8, -0.8], [0.8, -0.8], [-0.8, 0.8], [0.8, 0.8]])
    for lm, pos in zip(env.world.landmarks, corners, strict=True):
        lm.state.p_pos = pos.copy()
    agent_pos = corners.copy()
    agent_pos[1] = corners[0] + [0.2, 0.0]
    for agent, pos in zip(env.world.agents, agent_pos, strict=True):
        agent.state.p_pos = pos.copy()
        agent.state.p_vel = np.zeros(2)
    _, rewards, _, _, infos = env.step(dict.fromkeys(env.agents, 0))
    return rewards, infos


@pytest.mark.parametrize(
    ("mode", "expected"),
    [
        ("shared", [-1.2, -1.2, -0.7, -0.7]),  # 0.5 * (-1.4) - 0.5 * c_i
        ("private", [-0.5, -3.3, 0.0, 0.0]),  # -4 * 0.5 * m_i - 0.5 * c_i
        ("nearest", [-1.0, -1.2, 0.0, 0.0]),  # -(own nearest landmark distance) - c_i
    ],
)
def test_crafted_rewards_and_infos(mode: str, expected: list[float]) -> None:
    rewards, infos = _crafted_step(mode)
    np.testing.assert_allclose([rewards[f"agent_{i}"] for i in range(4)], expected, atol=1e-9)
    for info in infos.values():
        assert info["team_reward"] == pytest.approx(-0.95, abs=1e-9)
        assert info["occupied_landmarks"] == 3
        assert info["collisions"] == 1


def test_local_ratio_and_n_change_private_weights() -> None:
    env = parallel_env(N=3, local_ratio=0.2)
    assert env.state_space.shape == (3 * 18,)
    env.reset(seed=5)
    rng = np.random.default_rng(5)
    for _ in range(20):
        _, rewards, _, _, infos = env.step(_random_actions(env, rng))
        lm_min, _, coll = _reference_terms(env)
        for i, agent in enumerate(env.possible_agents):
            assert rewards[agent] == pytest.approx(-3 * 0.8 * lm_min[i] - 0.2 * coll[i], abs=1e-12)
        assert np.mean(list(rewards.values())) == pytest.approx(infos["agent_0"]["team_reward"], abs=1e-9)


def test_invalid_mode_raises() -> None:
    with pytest.raises(ValueError, match="shared.*private.*nearest"):
        parallel_env(reward_mode="global")


def test_pickle_roundtrip_keeps_kwargs() -> None:
    env = parallel_env(N=3, reward_mode="nearest", max_cycles=7, continuous_actions=True)
    clone = pickle.loads(pickle.dumps(env))
    assert clone.reward_mode == "nearest" and clone.max_cycles == 7 and clone.possible_agents == env.possible_agents
    assert clone.action_space("agent_0").shape == (5,)
    obs_a, _ = env.reset(seed=11)
    obs_b, _ = clone.reset(seed=11)
    np.testing.assert_array_equal(obs_a["agent_2"], obs_b["agent_2"])


@pytest.mark.parametrize(
    ("mode", "continuous", "kwargs"),
    [
        ("private", False, {}),
        ("nearest", True, {}),
        ("shared", False, {"terminate_on_success": True, "N": 2}),
    ],
)
def test_fast_step_is_mpe2s_parallel_step_to_the_bit(mode, continuous, kwargs) -> None:
    # The one-pass step against mpe2's own AEC-to-parallel path, across episode ends (max_cycles 7).
    make = lambda fast: parallel_env(  # noqa: E731
        reward_mode=mode, continuous_actions=continuous, max_cycles=7, fast_step=fast, **kwargs
    )
    fast, slow = make(True), make(False)
    assert fast.fast_step and not slow.fast_step
    rng = np.random.default_rng(0)
    for episode in range(6):
        outs = [env.reset(seed=episode) for env in (fast, slow)]
        while slow.agents:
            if continuous:
                actions = {a: rng.random(5).astype(np.float32) for a in slow.agents}
            else:
                actions = {a: int(rng.integers(5)) for a in slow.agents}
            outs = [env.step(actions) for env in (fast, slow)]
            (obs_f, rew_f, term_f, trunc_f, info_f), (obs_s, rew_s, term_s, trunc_s, info_s) = outs
            assert obs_f.keys() == obs_s.keys()
            for a in obs_s:
                assert obs_f[a].dtype == obs_s[a].dtype and np.array_equal(obs_f[a], obs_s[a])
            assert rew_f == rew_s and all(np.copysign(1, rew_f[a]) == np.copysign(1, rew_s[a]) for a in rew_s)
            assert (term_f, trunc_f, info_f) == (term_s, trunc_s, info_s)
            assert fast.agents == slow.agents
            # mpe2's own bookkeeping is left as its path leaves it.
            raw_f, raw_s = fast._raw, slow._raw
            assert raw_f.agent_selection == raw_s.agent_selection and raw_f.steps == raw_s.steps
            assert raw_f._cumulative_rewards == raw_s._cumulative_rewards and raw_f.rewards == raw_s.rewards
            for e_f, e_s in zip(raw_f.world.entities, raw_s.world.entities, strict=True):
                assert np.array_equal(e_f.state.p_pos, e_s.state.p_pos)
                assert np.array_equal(e_f.state.p_vel, e_s.state.p_vel)
    assert fast._raw.agents == slow._raw.agents == []


def test_fast_step_refuses_what_mpe2_refuses() -> None:
    env = parallel_env(fast_step=True)
    env.reset(seed=0)
    with pytest.raises(AssertionError, match="action is not in action space"):
        env.step({a: 7 for a in env.agents})
    with pytest.raises(KeyError):
        env.step({"agent_0": 0})
