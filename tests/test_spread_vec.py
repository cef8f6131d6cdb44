"""Tests for :mod:`sb3_deco_envs.spread_vec` (equal to mpe2 step by step) and :mod:`sb3_deco.common.vec_env.batched`."""

from __future__ import annotations

import copy
import time

import numpy as np
import pytest

from sb3_deco.common.vec_env.batched import BatchedJointEnv, is_batched_env
from sb3_deco.common.vec_env.joint import JointVecEnv
from sb3_deco_envs.spread import REWARD_MODES, PrivateSpread
from sb3_deco_envs.spread_vec import VectorSpread, batched_env

TOL = 1e-6


def _pairs(vec: VectorSpread) -> list[PrivateSpread]:
    return [vec.make_parallel_env() for _ in range(vec.num_envs)]


def _world(env: PrivateSpread) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    world = env.world
    agents = np.array([a.state.p_pos for a in world.agents])
    vel = np.array([a.state.p_vel for a in world.agents])
    landmarks = np.array([lm.state.p_pos for lm in world.landmarks])
    return agents, vel, landmarks


def _assert_same_world(vec: VectorSpread, refs: list[PrivateSpread]) -> None:
    for k, ref in enumerate(refs):
        agents, vel, landmarks = _world(ref)
        np.testing.assert_allclose(vec.agent_pos[k], agents, rtol=0, atol=TOL)
        np.testing.assert_allclose(vec.agent_vel[k], vel, rtol=0, atol=TOL)
        np.testing.assert_allclose(vec.landmark_pos[k], landmarks, rtol=0, atol=TOL)


def _actions(vec: VectorSpread, rng: np.random.Generator, crowd: bool) -> dict[str, np.ndarray]:
    """Random actions, or with ``crowd`` every agent heading for the origin so that they collide often."""
    n_envs = vec.num_envs
    acts: dict[str, np.ndarray] = {}
    pos = vec.agent_pos
    for i, agent in enumerate(vec.possible_agents):
        x, y = pos[:, i, 0], pos[:, i, 1]
        if vec.continuous_actions:
            act = rng.uniform(0, 1, (n_envs, 5)).astype(np.float32)
            if crowd:
                act[:, 1], act[:, 2], act[:, 3], act[:, 4] = x > 0, x < 0, y > 0, y < 0
            acts[agent] = act
        elif crowd:
            acts[agent] = np.where(np.abs(x) > np.abs(y), np.where(x > 0, 1, 2), np.where(y > 0, 3, 4))
        else:
            acts[agent] = rng.integers(0, 5, n_envs)
    return acts


def _run_against_mpe2(
    seed: int, steps: int, crowd: bool = False, num_envs: int = 3, **kwargs: object
) -> dict[str, int]:
    """Step VectorSpread and one PrivateSpread per copy with the same actions; assert equality at every step.

    :return: counters of what the run covered (episode ends, collisions).
    """
    vec = VectorSpread(num_envs=num_envs, **kwargs)  # type: ignore[arg-type]
    refs = _pairs(vec)
    obs, _ = vec.reset(seed=seed)
    ref_obs = [ref.reset(seed=seed + k)[0] for k, ref in enumerate(refs)]
    _assert_same_world(vec, refs)
    for agent in vec.possible_agents:
        assert obs[agent].dtype == np.float32 and obs[agent].shape == (num_envs, vec.obs_dim)
        np.testing.assert_allclose(obs[agent], np.stack([o[agent] for o in ref_obs]), rtol=0, atol=TOL)
    rng = np.random.default_rng(seed)
    counts = {"ends": 0, "collisions": 0}
    for _ in range(steps):
        acts = _actions(vec, rng, crowd)
        obs, rewards, terms, truncs, infos = vec.step(acts)
        for k, ref in enumerate(refs):
            r_obs, r_rew, r_term, r_trunc, r_info = ref.step(
                {a: acts[a][k] if vec.continuous_actions else int(acts[a][k]) for a in vec.possible_agents}
            )
            done = all(r_trunc.values()) or any(r_term.values())
            assert bool(infos["done"][k]) == done
            seen = infos["final_obs"] if done else obs
            for a in vec.possible_agents:
                np.testing.assert_allclose(seen[a][k], r_obs[a], rtol=0, atol=TOL)
                assert abs(rewards[a][k] - r_rew[a]) <= TOL
                assert bool(truncs[a][k]) == r_trunc[a] and bool(terms[a][k]) == r_term[a]
                if not done:
                    assert not infos["final_obs"][a][k].any()
            first = r_info[vec.possible_agents[0]]
            assert abs(infos["team_reward"][k] - first["team_reward"]) <= TOL
            assert infos["occupied_landmarks"][k] == first["occupied_landmarks"]
            assert infos["collisions"][k] == first["collisions"]
            counts["collisions"] += first["collisions"]
            if done:
                counts["ends"] += 1
                # mpe2 continues the copy's generator: the new episode must start identically.
                new_obs, _ = ref.reset()
                for a in vec.possible_agents:
                    np.testing.assert_allclose(obs[a][k], new_obs[a], rtol=0, atol=TOL)
        _assert_same_world(vec, refs)
    return counts


@pytest.mark.parametrize("continuous", [False, True])
@pytest.mark.parametrize("mode", REWARD_MODES)
def test_equals_mpe2(mode: str, continuous: bool) -> None:
    counts = _run_against_mpe2(seed=3, steps=25, reward_mode=mode, continuous_actions=continuous, max_cycles=10)
    assert counts["ends"] == 2 * 3  # two whole episodes per copy: auto-reset covered


@pytest.mark.parametrize("continuous", [False, True])
def test_equals_mpe2_with_collisions(continuous: bool) -> None:
    counts = _run_against_mpe2(
        seed=11, steps=45, crowd=True, continuous_actions=continuous, max_cycles=20, local_ratio=0.3
    )
    assert counts["ends"] == 2 * 3
    assert counts["collisions"] > 20  # the contact-force path was exercised, many times


@pytest.mark.parametrize("N", [1, 3, 6])
def test_equals_mpe2_other_sizes(N: int) -> None:
    counts = _run_against_mpe2(seed=7, steps=22, crowd=N > 1, N=N, num_envs=2, max_cycles=10, reward_mode="nearest")
    assert counts["ends"] == 2 * 2
    if N > 1:
        assert counts["collisions"] > 0


def test_reset_distribution_matches_mpe2() -> None:
    vec = VectorSpread(num_envs=200)
    obs, _ = vec.reset(seed=0)
    ref = vec.make_parallel_env()
    pos, landmarks = vec.agent_pos, vec.landmark_pos
    for s in range(200):
        ref_obs, _ = ref.reset(seed=s)
        agents_s, _, landmarks_s = _world(ref)
        assert np.array_equal(pos[s], agents_s) and np.array_equal(landmarks[s], landmarks_s)
        for a in vec.possible_agents:
            assert np.array_equal(obs[a][s], ref_obs[a])
    # Unseeded resets continue each copy's stream, as mpe2's reset() does.
    vec.reset()
    ref.reset(seed=5)
    ref.reset()
    assert np.array_equal(vec.agent_pos[5], _world(ref)[0])


def test_spaces_api_and_options() -> None:
    for continuous in (False, True):
        vec = batched_env(num_envs=2, continuous_actions=continuous)
        ref = vec.make_parallel_env()
        assert isinstance(ref, PrivateSpread) and ref.max_cycles == 30 and ref.reward_mode == "private"
        assert vec.possible_agents == ref.possible_agents == [f"agent_{i}" for i in range(4)]
        for a in vec.possible_agents:
            assert vec.observation_space(a) == ref.observation_space(a)
            assert vec.action_space(a) == ref.action_space(a)
        assert vec.observation_space("agent_0").shape == (24,) and vec.state_space == ref.state_space
    assert VectorSpread.is_batched and VectorSpread.state_is_concat_obs and is_batched_env(vec)
    assert not is_batched_env(ref)
    with pytest.raises(ValueError, match="curriculum"):
        VectorSpread(curriculum=True)
    with pytest.raises(ValueError, match="render_mode"):
        VectorSpread(render_mode="human")
    VectorSpread(curriculum=False, terminate_on_success=False)  # no-op values are fine
    with pytest.raises(ValueError, match="reward_mode"):
        VectorSpread(reward_mode="team")
    vec = VectorSpread(num_envs=2)
    with pytest.raises(RuntimeError, match="reset"):
        vec.step({a: np.zeros(2, dtype=np.int64) for a in vec.possible_agents})
    vec.reset(seed=0)
    with pytest.raises(ValueError, match="in \\[0, 5\\)"):
        vec.step({a: np.full(2, 5) for a in vec.possible_agents})
    with pytest.raises(ValueError, match="agent_3"):
        vec.step({a: np.zeros(2, dtype=np.int64) for a in vec.possible_agents[:3]})


def _joint_pair(n_envs: int, **kwargs: object) -> tuple[BatchedJointEnv, JointVecEnv]:
    batched = BatchedJointEnv(VectorSpread(num_envs=n_envs, **kwargs))  # type: ignore[arg-type]
    reference = JointVecEnv([lambda: PrivateSpread(**kwargs)] * n_envs)  # type: ignore[arg-type]
    return batched, reference


@pytest.mark.parametrize("continuous", [False, True])
def test_batched_joint_env_equals_joint_vec_env(continuous: bool) -> None:
    batched, reference = _joint_pair(3, max_cycles=4, reward_mode="nearest", continuous_actions=continuous)
    assert batched.agents == reference.agents and batched.num_envs == reference.num_envs == len(batched.envs)
    assert batched.state_space == reference.state_space and batched.state_dim == reference.state_dim == 96
    assert batched.uses_env_state is reference.uses_env_state is False
    assert batched.observation_spaces == reference.observation_spaces
    assert batched.action_spaces == reference.action_spaces
    for env in (batched, reference):
        env.seed(21)
    obs, states = batched.reset()
    ref_obs, ref_states = reference.reset()
    np.testing.assert_allclose(states, ref_states, rtol=0, atol=TOL)
    assert batched.states is states and batched.obs is obs
    rng = np.random.default_rng(0)
    ended = 0
    for _ in range(9):
        raw: list[np.ndarray]
        if continuous:
            raw = [rng.normal(0.5, 0.6, (3, 5)).astype(np.float32) for _ in batched.agents]  # some out of bounds
        else:
            raw = [rng.integers(0, 5, 3) for _ in batched.agents]
        acts = [batched.executed_action(i, a) for i, a in enumerate(raw)]
        np.testing.assert_array_equal(acts, [reference.executed_action(i, a) for i, a in enumerate(raw)])
        got, want = batched.step(acts), reference.step(acts)
        for field in ("states", "rewards", "team_rewards", "scores", "joint_actions", "terminal_states"):
            np.testing.assert_allclose(getattr(got, field), getattr(want, field), rtol=0, atol=TOL, err_msg=field)
        for field in ("terminated", "truncated"):
            np.testing.assert_array_equal(getattr(got, field), getattr(want, field), err_msg=field)
        for a in batched.agents:
            np.testing.assert_allclose(got.obs[a], want.obs[a], rtol=0, atol=TOL)
            np.testing.assert_allclose(got.terminal_obs[a], want.terminal_obs[a], rtol=0, atol=TOL)
        assert _same_infos(got.infos, want.infos)
        ended += int(got.dones.sum())
    assert ended == 2 * 3  # two episode boundaries crossed
    batched.close()
    reference.close()


def _same_infos(got: list, want: list) -> bool:
    for g, w in zip(got, want, strict=True):
        assert g.keys() == w.keys()
        for a in g:
            assert g[a].keys() == w[a].keys()
            for key in g[a]:
                assert abs(g[a][key] - w[a][key]) <= TOL, key
    return True


def test_batched_joint_env_rejects_non_finite_rewards() -> None:
    class NanSpread(VectorSpread):
        def step(self, actions):  # type: ignore[no-untyped-def]
            out = super().step(actions)
            out[1]["agent_2"][1] = np.nan
            return out

    joint = BatchedJointEnv(NanSpread(num_envs=2))
    joint.reset()
    with pytest.raises(ValueError, match=r"agent_2.*\[1\]"):
        joint.step([np.zeros(2, dtype=np.int64)] * 4)
    with pytest.raises(ValueError, match="not a batched env"):
        BatchedJointEnv(PrivateSpread())


def test_speed_sanity() -> None:
    """Prints the speed-up over mpe2 (not asserted: timings depend on the machine)."""
    vec, refs = VectorSpread(num_envs=8), [PrivateSpread() for _ in range(8)]
    vec.reset(seed=0)
    for k, ref in enumerate(refs):
        ref.reset(seed=k)
    acts = np.random.default_rng(0).integers(0, 5, (60, 4, 8))
    start = time.perf_counter()
    for t in range(60):
        vec.step({a: acts[t, i] for i, a in enumerate(vec.possible_agents)})
    fast = time.perf_counter() - start
    start = time.perf_counter()
    for t in range(60):
        for k, ref in enumerate(refs):
            if not ref.agents:
                ref.reset()
            ref.step({a: int(acts[t, i, k]) for i, a in enumerate(ref.possible_agents)})
    slow = time.perf_counter() - start
    print(f"\njoint steps/s of 8 copies: VectorSpread {60 / fast:.0f}, 8 mpe2 envs {60 / slow:.0f}")


def assert_final_observation_contract(
    joint: BatchedJointEnv, actions: list[dict[str, np.ndarray]], reference: list[dict[str, np.ndarray]]
) -> int:
    """
    Step ``joint`` (reset already) with ``actions`` next to ``reference``, the observations of the same steps from a
    twin whose copies never end: where a copy ends, its final observation and final state must be the twin's, and
    its returned observation a fresh one; the copies going on must match the twin. Each copy is compared up to its
    first end (after a reset it starts a new episode the twin does not).

    :return: the number of steps at which some copies ended and others did not
    """
    ended_before = np.zeros(joint.num_envs, dtype=bool)
    staggered = 0
    for act, ref in zip(actions, reference, strict=False):
        step = joint.step([joint.executed_action(i, act[a]) for i, a in enumerate(joint.agents)])
        new, going = step.dones & ~ended_before, ~step.dones & ~ended_before
        staggered += int(step.dones.any() and not step.dones.all())
        for a in joint.agents:
            np.testing.assert_allclose(step.terminal_obs[a][new], ref[a][new], rtol=0, atol=1e-6)
            np.testing.assert_allclose(step.obs[a][going], ref[a][going], rtol=0, atol=1e-6)
            assert not np.any(step.terminal_obs[a][~step.dones]), "rows of copies that go on are zeros"
            if new.any():
                assert not np.allclose(step.obs[a][new], ref[a][new]), "an ended copy returns its reset observation"
        if new.any():
            want = np.concatenate([ref[a][new] for a in joint.agents], axis=1)
            np.testing.assert_allclose(step.terminal_states[new], want, rtol=0, atol=1e-6)
        ended_before |= step.dones
        if ended_before.all():
            break
    return staggered


def test_copies_ending_at_different_steps_keep_their_own_final_observations() -> None:
    """The batched-env contract for VectorSpread: copy k starts k steps into its episode, so copies end apart."""
    vec = VectorSpread(num_envs=4, N=3, max_cycles=8)
    joint = BatchedJointEnv(vec)
    joint.seed(5)
    joint.reset()
    vec._steps[:] = np.arange(vec.num_envs)  # stagger the copies' episode clocks
    twin = copy.deepcopy(vec)
    twin.max_cycles = 10**9  # the same copies, never ending
    rng = np.random.default_rng(0)
    actions = [{a: rng.integers(0, 5, vec.num_envs) for a in vec.possible_agents} for _ in range(8)]
    reference = [twin.step({a: act[a].copy() for a in act})[0] for act in actions]
    assert assert_final_observation_contract(joint, actions, reference) == 4, "one copy ends at each of 4 steps"


def test_batched_joint_env_refuses_final_observations_without_a_row_per_copy() -> None:
    class CompactFinalObs(VectorSpread):
        """Gives only the ended copies' rows, which the contract does not allow."""

        def step(self, actions):  # type: ignore[no-untyped-def]
            out = super().step(actions)
            done = out[4]["done"]
            out[4]["final_obs"] = {a: o[done] for a, o in out[4]["final_obs"].items()}
            return out

    joint = BatchedJointEnv(CompactFinalObs(num_envs=3, N=3, max_cycles=2))
    joint.seed(0)
    joint.reset()
    joint.env._steps[:] = [0, 1, 0]  # copy 1 ends at the first step, alone
    with pytest.raises(ValueError, match=r"CompactFinalObs's infos\['final_obs'\]\['agent_0'\] has shape \(1, 18\)"):
        joint.step([np.zeros(3, dtype=np.int64)] * 3)
