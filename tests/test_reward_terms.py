"""The team-reward estimator as a sum of per-agent terms (``EstimatorConfig(form="terms")``)."""

from __future__ import annotations

import warnings

import networkx as nx
import numpy as np
import pytest
import torch as th

from sb3_deco import DecoTeam, EstimatorConfig, QDeco, VDeco
from sb3_deco.common.team.builder import link_reward_terms
from sb3_deco_envs.credit_bed import CreditBed

N = 6


def bed_team(algo: type = QDeco, **kwargs) -> DecoTeam:
    kwargs.setdefault("estimator", EstimatorConfig(form="terms", net_arch=[16]))
    return DecoTeam(
        algo,
        lambda: CreditBed(n_agents=N, coupling="neighbour"),
        nx.cycle_graph(N),
        n_envs=2,
        seed=3,
        n_steps=16,
        batch_size=32,
        **kwargs,
    )


def rollout_inputs(team: DecoTeam) -> tuple[np.ndarray, np.ndarray]:
    buf = team.models["agent_0"].rollout_buffer
    return buf.flat("states").copy(), buf.flat("joint_actions").copy()


def test_each_term_reads_its_ring_neighbourhood_and_adds_its_neighbours_terms(one_torch_thread):
    team = bed_team()
    for i, model in enumerate(team.models.values()):
        estimator = model.estimator
        ring = sorted({(i - 1) % N, i, (i + 1) % N})
        assert [p.agent_index for p in estimator.peers] == [j for j in ring if j != i]
        # Discrete(4) actions are one-hot blocks of 4 columns: the term reads its three agents' blocks.
        assert list(estimator.own_columns) == [4 * j + c for j in ring for c in range(4)]
        assert estimator.input_dim == model.state_dim + 12
        # Its term is fitted to its own reward alone: nothing of it is mixed.
        assert estimator.consensus_vector().numel() == 0
        assert model.consensus_vector().numel() == 1  # μ


def test_the_team_estimate_is_the_mean_of_the_neighbourhood_terms_and_mu_for_the_rest(one_torch_thread):
    team = bed_team()
    team.learn(64)
    states, joint = rollout_inputs(team)
    models = list(team.models.values())
    for i, model in enumerate(models):
        total = np.zeros(len(states))
        for j in sorted({(i - 1) % N, i, (i + 1) % N}):
            # Agent j's term on its own columns, read from its own network and inputs built here.
            columns = np.concatenate([np.arange(4 * k, 4 * k + 4) for k in sorted({(j - 1) % N, j, (j + 1) % N})])
            x = th.as_tensor(np.concatenate([states, joint[:, columns]], axis=1), dtype=th.float32)
            with th.no_grad():
                total += models[j].reward_estimator(x).numpy().astype(np.float64)
        expected = (total + (N - 3) * model.mu) / N
        got = model._estimate_team_reward(states, joint)
        # The same float32 network calls, summed in another order and precision: equal to float32 rounding.
        np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)


def test_each_term_fits_the_agents_own_reward_and_trains(one_torch_thread):
    team = bed_team()
    team.learn(128)
    for model in team.models.values():
        inputs, targets = model.estimator.fit_data
        own = model.rollout_buffer.flat("private_rewards")
        np.testing.assert_array_equal(targets[-len(own) :].cpu().numpy(), own)
        assert all(th.isfinite(p).all() for p in model.reward_estimator.parameters())


def test_vdeco_fits_its_truncated_estimator_to_the_terms_estimate(one_torch_thread):
    team = bed_team(VDeco, config={"stack_agents": False})
    model = team.models["agent_2"]
    seen = []
    fit = model.truncated.fit
    model.truncated.fit = lambda inputs, targets, n: seen.append(targets.clone()) or fit(inputs, targets, n)
    team.learn(64)
    states, joint = rollout_inputs(team)
    # The last rollout's targets of ζ are r̂ from the terms, as fitted before the update (which leaves them be).
    np.testing.assert_allclose(seen[-1].numpy(), model._estimate_team_reward(states, joint), rtol=1e-6)


def test_a_saved_terms_team_loads_with_its_neighbourhoods(one_torch_thread, tmp_path):
    team = bed_team()
    team.learn(64)
    states, joint = rollout_inputs(team)
    before = {a: m._estimate_team_reward(states, joint) for a, m in team.models.items()}
    team.save(str(tmp_path / "team"))
    loaded = DecoTeam.load(str(tmp_path / "team"), lambda: CreditBed(n_agents=N, coupling="neighbour"))
    for agent, model in loaded.models.items():
        assert model.estimator_config.form == "terms"
        assert [p.agent_index for p in model.estimator.peers] == [
            p.agent_index for p in team.models[agent].estimator.peers
        ]
        np.testing.assert_array_equal(model._estimate_team_reward(states, joint), before[agent])


def test_a_neighbourhood_outside_the_process_is_refused(one_torch_thread):
    team = bed_team()
    some = {a: m for a, m in team.models.items() if a in ("agent_0", "agent_1")}
    with pytest.raises(ValueError, match=r"agent_0's reward estimator \(form='terms'\) adds the terms of agents \[5\]"):
        link_reward_terms(some)


def test_terms_estimator_settings_are_checked():
    with pytest.raises(ValueError, match="EstimatorConfig.form must be one of"):
        EstimatorConfig(form="sum")
    with pytest.raises(ValueError, match="form='terms' needs the 'mlp' architecture"):
        EstimatorConfig(form="terms", architecture="pooled")


def test_a_terms_estimator_defaults_to_a_fast_fit_and_the_joint_one_keeps_the_papers():
    terms, joint = EstimatorConfig(form="terms"), EstimatorConfig()
    assert (terms.optimizer_class, terms.learning_rate, terms.epochs) == (th.optim.Adam, 0.003, 16)
    assert (joint.optimizer_class, joint.learning_rate, joint.epochs) == (th.optim.SGD, 0.05, 4)
    assert EstimatorConfig(form="terms", learning_rate=0.01).learning_rate == 0.01


def test_the_stacked_fit_of_the_terms_equals_the_per_agent_fits(one_torch_thread):
    estimates = []
    for stack in (True, False):
        team = bed_team(config={"stack_agents": stack})
        team.learn(96)
        if stack:
            states, joint = rollout_inputs(team)
        estimates.append([m._estimate_team_reward(states, joint) for m in team.models.values()])
    # The batched product may take other BLAS kernels than F.linear: equal to float32 rounding, not bit for bit.
    np.testing.assert_allclose(np.array(estimates[0]), np.array(estimates[1]), rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("form", ["joint", "terms"])
def test_only_a_joint_estimator_is_warned_about_for_explaining_little_of_the_team_reward(one_torch_thread, form):
    team = bed_team(estimator=EstimatorConfig(form=form, net_arch=[16]))
    team.learn(32)
    for model in team.models.values():  # an estimate that explains nothing of r̄
        model._estimate_team_reward = lambda states, joint: np.zeros(len(states))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for _ in range(25):
            team.monitor.record_estimator_error(team.models)
    warned = [w for w in caught if "explained less than 10%" in str(w.message)]
    assert len(warned) == (1 if form == "joint" else 0)
