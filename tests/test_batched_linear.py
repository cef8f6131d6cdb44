"""The online linear experiment: feature-table models, step-count schedules, and the batched path's equality
with the per-agent SB3 path (docs/algorithms.md)."""

import networkx as nx
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback

from sb3_deco import DecoTeam, QCentral, QDecentral, QDeco, QDecoJointCritic, VCentral, VDecentral, VDeco
from sb3_deco.common.agent.linear_policy import JointFeatureCritic
from sb3_deco.common.estimation.linear_features import FeatureTableRegressor
from sb3_deco.common.schedules import StepDecay
from sb3_deco.common.utils import flatten_batch
from sb3_deco.contrib.linear.batched_team import BatchedLinearTeam, online_linear_kwargs
from sb3_deco_envs import random_mdp
from sb3_deco_envs import random_mdp_exact as mdp_exact

ENV_KWARGS = dict(n_agents=5, n_states=6, seed=3)
VARIANTS = [QDeco, VDeco, QCentral, VCentral, QDecentral, VDecentral]


def make_env():
    return random_mdp.parallel_env(**ENV_KWARGS)


def onehot_rows(space_sizes, values):
    """``[onehot(v_1), onehot(v_2), ...]`` rows for integer columns ``values`` of shape (batch, m)."""
    parts = [flatten_batch(spaces.Discrete(n), values[:, k]) for k, n in enumerate(space_sizes)]
    return th.as_tensor(np.concatenate(parts, axis=1))


def test_feature_table_models_read_the_env_tables():
    env = make_env()
    n, s, a = env.n_agents, env.n_states, env.n_actions
    rng = np.random.default_rng(0)
    states = rng.integers(s, size=32)
    joint = rng.integers(a, size=(32, n))
    regressor = FeatureTableRegressor(env.reward_features_flat, a)
    regressor.weight.data = th.as_tensor(rng.normal(size=regressor.weight.shape), dtype=th.float32)
    x = onehot_rows([s] + [a] * n, np.column_stack([states, joint]))
    expected = env.reward_features[(states, *joint.T)] @ regressor.weight.detach().numpy()
    np.testing.assert_allclose(regressor(x).detach().numpy(), expected, rtol=1e-5, atol=1e-5)

    # The joint critic reads the canonical [s, a^1, ..., a^N]; substituting b into agent i's block gives (b, a^{-i}).
    critic = JointFeatureCritic(env.reward_features_flat, a)
    critic.weight.data = th.as_tensor(rng.normal(size=critic.weight.shape), dtype=th.float32)
    out = critic(x).detach().numpy()
    assert out.shape == (32, 1)
    np.testing.assert_allclose(
        out[:, 0], env.reward_features[(states, *joint.T)] @ critic.weight.detach().numpy(), rtol=1e-5, atol=1e-5
    )


class _Recorder(BaseCallback):
    """Agent 0's copy records each rollout's joint action and the joint critics' bootstrap draw."""

    def __init__(self, log):
        super().__init__()
        self.log = log

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        if self.model.agent_index != 0:
            return
        buf = self.model.rollout_buffer
        self.log["act"].append(buf.joint_actions[0, 0].reshape(-1, 2).argmax(axis=1))
        if buf.last_joint_actions is not None:
            self.log["bootstrap"].append(buf.last_joint_actions[0].reshape(-1, 2).argmax(axis=1))


def _per_agent_parameters(team):
    out = {"theta": [], "critic": [], "mu": [], "lambda": [], "zeta": []}
    for model in team.models.values():
        out["theta"].append(model.policy.theta.detach().numpy())
        out["critic"].append(model.policy.critic.weight.detach().numpy().squeeze())
        out["mu"].append(model.mu)
        if model.uses_reward_estimator:
            out["lambda"].append(model.reward_estimator.weight.detach().numpy())
        if getattr(model, "uses_truncated_estimator", False):
            out["zeta"].append(model.truncated_estimator.weight.detach().numpy())
    return {k: np.array(v, dtype=np.float64) for k, v in out.items() if v}


@pytest.mark.parametrize("algo", VARIANTS)
def test_batched_path_matches_the_per_agent_path_over_many_iterations(algo):
    # The paper's two algorithms over 200 iterations, where rounding has had longest to drift; the baselines,
    # which share their steps, over 100.
    compare_paths(algo, {}, iterations=200 if algo in (QDeco, VDeco) else 100)


@pytest.mark.parametrize(
    ("algo", "options"),
    [
        (QDeco, {"mu_source": "estimate"}),
        (VDeco, {"mu_source": "estimate"}),
        (QDeco, {"actor_warmup_steps": 50}),
        (VCentral, {"actor_warmup_steps": 50}),
        (VDeco, {"mu_source": "estimate", "actor_warmup_steps": 50}),
        (VDeco, {"estimator_step": "nlms"}),
        (VDecentral, {"estimator_step": "nlms"}),
        (QDeco, {"mu_source": "estimate", "actor_warmup_steps": 50, "estimator_step": "nlms"}),
        (QDecoJointCritic, {"mu_source": "estimate", "estimator_step": "nlms"}),
    ],
)
def test_batched_path_matches_the_per_agent_path_with_each_option(algo, options):
    # 100 iterations: past the 50 of the actor's warm-up, and the policies have moved (asserted below).
    compare_paths(algo, options, iterations=100)


@pytest.mark.parametrize("algo", [QDeco, VDecentral])
def test_batched_path_matches_the_per_agent_path_with_wmsr(algo):
    # The batched team's W-MSR trims as the per-agent team's manager does (λ and μ; V-Decentral's critics too).
    compare_paths(algo, {}, iterations=50, aggregation="wmsr")


def compare_paths(algo, options, iterations, aggregation="mean"):
    env = make_env()
    graph = random_mdp.random_connected_graph(env.n_agents, 0.5, seed=1)
    # Large rates, so that the policies move well away from uniform within the iterations.
    actor, critic = StepDecay(2.0, 0.5), StepDecay(1.0, 0.6)
    consensus = {"rounds": 2, "edge_drop_prob": 0.3, "aggregation": aggregation}
    log = {"act": [], "bootstrap": []}
    kwargs = {**online_linear_kwargs(env, actor, critic), **options}
    team = DecoTeam(algo, make_env, graph, n_envs=1, seed=7, consensus=consensus, **kwargs)
    team.learn(iterations, callback=_Recorder(log))
    replay = {kind: iter(draws) for kind, draws in log.items()}

    def sampler(probs, kind):
        return next(replay[kind])

    batched = BatchedLinearTeam(
        algo,
        make_env(),
        graph,
        learning_rate=actor,
        critic_learning_rate=critic,
        estimator_learning_rate=StepDecay(0.5, 0.6),
        mu_learning_rate=critic,
        consensus_kwargs=consensus,
        seed=7,
        sampler=sampler,
        **options,
    )
    batched.learn(iterations)
    assert batched.t == iterations and len(log["act"]) == iterations
    per_agent = _per_agent_parameters(team)
    mine = batched.parameters()
    if algo.shares_critic:
        mine["critic"] = np.repeat(mine["critic"], env.n_agents, axis=0)
    assert set(per_agent) == set(mine)
    for name, value in per_agent.items():
        np.testing.assert_allclose(mine[name], value, rtol=1e-4, atol=2e-5, err_msg=name)
    assert np.abs(mine["theta"]).max() > 0.1, "the policies moved, so the comparison is not between two zeros"


def test_step_decay_values():
    assert StepDecay(2.0, 0.5).at(4) == pytest.approx(1.0) and StepDecay(2.0, 0.5).at(0) == pytest.approx(2.0)
    assert StepDecay(2.0, 0.5, offset=5).at(4) == pytest.approx(2 / 3) and StepDecay(2.0, 0.5, offset=3)(1.0) == 1.0
    with pytest.raises(ValueError, match="offset"):
        StepDecay(1.0, 0.5, offset=-1)


def test_step_decay_rates_continue_after_save_and_load(tmp_path):
    env = make_env()
    graph = nx.cycle_graph(env.n_agents)
    team = DecoTeam(
        QDeco,
        make_env,
        graph,
        n_envs=1,
        seed=0,
        **online_linear_kwargs(env, StepDecay(0.5, 0.95), StepDecay(1.0, 0.85)),
    )
    team.learn(50)
    lr = team.models["agent_0"].policy.optimizer.param_groups
    assert lr[0]["lr"] == pytest.approx(0.5 / 50**0.95) and lr[1]["lr"] == pytest.approx(1 / 50**0.85)
    team.save(tmp_path / "team")
    loaded = DecoTeam.load(tmp_path / "team", env=make_env)
    states = th.arange(env.n_states)
    for agent, original in team.models.items():
        copy = loaded.models[agent]
        with th.no_grad():
            assert th.equal(original.policy.action_probabilities(states), copy.policy.action_probabilities(states))
        assert th.equal(original.policy.critic.weight, copy.policy.critic.weight)
        assert th.equal(original.reward_estimator.weight, copy.reward_estimator.weight) and original.mu == copy.mu
    model = loaded.models["agent_0"]
    assert model.learning_rate == StepDecay(0.5, 0.95) and model.num_timesteps == 50
    loaded.learn(10, reset_num_timesteps=False)
    groups = model.policy.optimizer.param_groups
    assert groups[0]["lr"] == pytest.approx(0.5 / 60**0.95) and groups[1]["lr"] == pytest.approx(1 / 60**0.85)
    probs = model.policy.action_probabilities(th.arange(env.n_states)).detach().numpy()
    theta = model.policy.theta.detach().numpy()
    logits = env.policy_features[0] @ theta
    expected = np.exp(logits) / np.exp(logits).sum(axis=1, keepdims=True)
    np.testing.assert_allclose(probs, expected, rtol=1e-5)


def test_linear_policy_ceiling_lies_between_uniform_and_optimal():
    env = random_mdp.parallel_env(n_agents=2, n_states=3, seed=4)
    ceiling, theta = mdp_exact.boltzmann_policy_ceiling(env, steps=300, lr=0.1, restarts=1)
    logits = np.einsum("nsal,nl->nsa", env.policy_features, theta)
    probs = np.exp(logits) / np.exp(logits).sum(axis=-1, keepdims=True)
    assert ceiling == pytest.approx(mdp_exact.average_reward(env, probs), abs=1e-9)
    uniform = mdp_exact.average_reward(env, mdp_exact.uniform_policies(env))
    assert uniform + 0.01 < ceiling <= mdp_exact.optimal_average_reward(env) + 1e-9


def test_linear_experiment_record_rechecks_its_exact_j():
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
    import linear_random_mdp as study

    record = study.one_run(
        study.Run("V-Deco", 0, iterations=60, alpha_scale=1.0, beta_scale=30.0, n_agents=3, n_states=4, record_every=20)
    )
    env = random_mdp.parallel_env(n_agents=3, n_states=4, seed=0)
    policies = np.array(record["policies"])
    assert policies.shape == (3, 4, 2)
    np.testing.assert_allclose(policies.sum(axis=-1), 1.0)
    assert record["J"] == pytest.approx(mdp_exact.average_reward(env, policies))
    assert record["curve"]["t"] == [20, 40, 60] and record["values"]["kind"] == "V(s)"
    assert record["values_at"] == 60 and record["values"]["mae"] >= 0
