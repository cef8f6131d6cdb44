"""Write the saved teams of ``tests/test_saved_formats.py`` and the predictions they must keep giving.

    python tests/data/make_saved_teams.py

The files under ``tests/data/saved_teams/`` were written by sb3_deco 0.1 and are checked in, so that the test loads
teams saved by an older version of the library. Run this script again only when the save format changes on
purpose (and say so in the changelog): rerunning it after an ordinary change would hide exactly what the test is
there to catch.
"""

from __future__ import annotations

import json
import os
import shutil

import networkx as nx
import numpy as np
import torch as th

from sb3_deco import DecoTeam, QDeco, VDeco
from sb3_deco.common.team.callbacks import TeamCheckpointCallback
from sb3_deco_envs import spread

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.join(HERE, "saved_teams")
#: Each saved team: the algorithm, its env's keywords, and how it was saved.
CASES = {
    "qdeco_discrete": (QDeco, {"N": 2, "max_cycles": 10}, "save"),
    "qdeco_discrete_replay": (QDeco, {"N": 2, "max_cycles": 10}, "save_replay"),
    "vdeco_box": (VDeco, {"N": 2, "max_cycles": 10, "continuous_actions": True}, "save"),
    "qdeco_checkpoints": (QDeco, {"N": 2, "max_cycles": 10}, "checkpoint"),
}
PROBE_SEEDS = (0, 1, 2)


def env_factory(env_kwargs: dict):
    return lambda: spread.parallel_env(**env_kwargs)


def probe(team: DecoTeam, env_kwargs: dict) -> dict[str, list]:
    """:return: the team's deterministic actions on the first observations of a few seeded resets"""
    env = spread.parallel_env(**env_kwargs)
    actions: dict[str, list] = {}
    for seed in PROBE_SEEDS:
        obs, _ = env.reset(seed=seed)
        for agent, action in team.predict(obs, deterministic=True)[0].items():
            actions.setdefault(agent, []).append(np.asarray(action, dtype=np.float64).tolist())
    return actions


def estimates(team: DecoTeam) -> dict[str, list]:
    """:return: each agent's reward estimate on a few fixed random states and joint actions"""
    out = {}
    for agent, model in team.models.items():
        rng = np.random.default_rng(0)
        states = rng.uniform(-1, 1, (4, model.state_dim)).astype(np.float32)
        joint = rng.uniform(0, 1, (4, model.joint_action_dim)).astype(np.float32)
        out[agent] = np.asarray(model.predict_team_reward(states, joint), dtype=np.float64).ravel().tolist()
    return out


def main() -> None:
    th.set_num_threads(1)
    shutil.rmtree(ROOT, ignore_errors=True)
    os.makedirs(ROOT)
    expected = {}
    for name, (algo, env_kwargs, how) in CASES.items():
        team = DecoTeam(
            algo,
            env_factory(env_kwargs),
            nx.path_graph(2),
            seed=0,
            n_steps=32,
            batch_size=32,
            n_epochs=1,
            policy_kwargs={"net_arch": [8]},
            estimator_buffer_size=256,
        )
        path = os.path.join(ROOT, name)
        if how == "checkpoint":
            team.learn(128, callback=TeamCheckpointCallback(save_freq=64, save_path=path, include_replay=False))
        else:
            team.learn(64)
            team.save(path, include_replay=how == "save_replay")
        expected[name] = {
            "env_kwargs": env_kwargs,
            "num_timesteps": team.num_timesteps,
            "actions": probe(team, env_kwargs),
            "estimates": estimates(team),
        }
    with open(os.path.join(ROOT, "expected.json"), "w") as f:
        json.dump(expected, f, indent=2)


if __name__ == "__main__":
    main()
