"""Env copies in worker processes: the same run as in-process, and errors that name the worker."""

import networkx as nx
import numpy as np
import pytest

from sb3_deco import DecoTeam, QDeco, VDeco
from sb3_deco.common.vec_env.subproc import SubprocJointVecEnv
from sb3_deco_envs import spread
from tests.conftest import TinyTeamEnv

SETTINGS = dict(n_envs=4, seed=3, n_steps=16, batch_size=32, n_epochs=2, estimator_batch_size=32)


def parameters(team):
    return {
        agent: np.concatenate([p.detach().numpy().ravel() for p in model.policy.parameters()])
        for agent, model in team.models.items()
    }


@pytest.mark.parametrize("algo", [QDeco, VDeco])
def test_workers_give_the_same_run_as_in_process(algo):
    make = lambda: spread.parallel_env(N=3, max_cycles=10)  # noqa: E731 (a lambda crosses to the workers too)
    runs = {}
    for workers in (0, 3):
        team = DecoTeam(algo, make, nx.cycle_graph(3), config={"env_workers": workers}, **SETTINGS)
        team.learn(256)
        runs[workers] = (parameters(team), team.evaluate(4, seed=0), team.models["agent_0"].mu)
        if workers:
            assert isinstance(team.joint_env, SubprocJointVecEnv) and len(team.joint_env._blocks) == 3
            # SB3's VecEnv calls reach the copies in the workers, in copy order.
            view = team.models["agent_1"].get_env()
            assert view.get_attr("max_cycles") == [10] * 4
            assert view.env_method("action_space", "agent_1", indices=[2]) == [make().action_space("agent_1")]
        team.close()
    (plain, score, mu), (workers, score_w, mu_w) = runs[0], runs[3]
    for agent in plain:
        np.testing.assert_array_equal(plain[agent], workers[agent])
    assert score == score_w and mu == mu_w


def test_a_saved_team_reloads_onto_workers_and_trains_on(tmp_path):
    make = lambda: TinyTeamEnv()  # noqa: E731
    team = DecoTeam(QDeco, make, nx.path_graph(3), **SETTINGS)
    team.learn(64)
    team.save(tmp_path / "team")
    loaded = DecoTeam.load(tmp_path / "team", env=make, config={"env_workers": 2})
    assert isinstance(loaded.joint_env, SubprocJointVecEnv)
    loaded.learn(64, reset_num_timesteps=False)
    assert loaded.num_timesteps == 128
    loaded.close()


def test_an_error_in_a_worker_names_it_and_the_copies():
    team = DecoTeam(
        QDeco, lambda: TinyTeamEnv(bad_reward=True), nx.path_graph(3), config={"env_workers": 2}, **SETTINGS
    )
    with pytest.raises(ValueError, match=r"in env worker 0 \(copies 0\.\.1\): non-finite reward"):
        team.learn(64)
    team.close()


def test_env_workers_are_checked():
    with pytest.raises(ValueError, match="env_workers must be between 1 and n_envs=4"):
        DecoTeam(QDeco, lambda: TinyTeamEnv(), nx.path_graph(3), config={"env_workers": 5}, **SETTINGS)
