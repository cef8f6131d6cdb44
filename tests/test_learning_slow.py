"""Long learning checks (``pytest -m slow``) on Spread.

- A trained team beats the uniform random policy (discrete actions): ``make demo``'s settings and budget
  (examples/train_spread.py, tuned preset, 400k joint steps), a few minutes per case on 2 cores.
- No collapse with Box actions: the library defaults on continuous Spread beat the stand-still
  policy (all-zero actions) by more than 2 standard errors of the paired difference over 100 reset seeds,
  after 300k joint steps on the vectorised Spread (about 3 minutes per case).
"""

import networkx as nx
import numpy as np
import pytest
import torch as th

from sb3_deco import DecoTeam, QDeco, VDeco
from sb3_deco.common.team.evaluation import evaluate_team, random_policy, run_episodes, stand_still_policy
from sb3_deco_envs import spread
from sb3_deco_envs.spread_vec import VectorSpread


@pytest.mark.slow
@pytest.mark.parametrize("algo", [QDeco, VDeco])
def test_team_beats_random_on_private_spread(algo):
    threads = th.get_num_threads()
    th.set_num_threads(1)  # as the demo: faster for these small networks
    try:
        _check_beats_random(algo)
    finally:
        th.set_num_threads(threads)


def _check_beats_random(algo) -> None:
    def make_env():
        return spread.parallel_env(N=4, max_cycles=30, reward_mode="private")

    team = DecoTeam(
        algo,
        make_env,
        nx.cycle_graph(4),
        n_envs=8,
        seed=0,
        n_steps=128,
        learning_rate=3e-4,
        estimator_learning_rate=0.1,
        estimator_epochs=8,
        estimator_kwargs={"architecture": "pooled"},
        consensus={"rounds": 40, "fit_blocks": 32},
    )
    team.learn(400_000)
    trained = team.evaluate(100, seed=10_000, return_episode_rewards=True, deterministic=False)
    env = make_env()
    rand = evaluate_team(env, random_policy(env, seed=0), 100, seed=10_000)
    diff = trained - rand
    se = diff.std(ddof=1) / np.sqrt(len(diff))
    assert diff.mean() >= 2.0 and diff.mean() > 3 * se, (diff.mean(), se)


@pytest.mark.slow
@pytest.mark.parametrize("algo", [QDeco, VDeco])
def test_library_defaults_do_not_collapse_on_continuous_spread(algo):
    threads = th.get_num_threads()
    th.set_num_threads(1)
    try:
        team = DecoTeam(algo, VectorSpread(num_envs=8, continuous_actions=True), nx.cycle_graph(4), seed=0)
        team.learn(300_000)
        trained = team.evaluate(100, seed=10_000, return_episode_rewards=True, deterministic=False)
        env = spread.parallel_env(continuous_actions=True)
        still = run_episodes(env, stand_still_policy(env), 100, seed=10_000).returns
    finally:
        th.set_num_threads(threads)
    diff = trained - still
    se = diff.std(ddof=1) / np.sqrt(len(diff))
    assert diff.mean() > 2 * se, (diff.mean(), se)
