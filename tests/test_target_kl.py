"""SB3 PPO's KL early stop (``target_kl``) in the one update loop: per agent, stacked or not."""

from __future__ import annotations

import functools
import math

import networkx as nx
import pytest
import torch as th
from stable_baselines3.common.logger import Logger

import sb3_deco.common.agent.update_loop as update_loop
from sb3_deco import DecoTeam, QDeco, VDeco
from sb3_deco.baselines import VIndependent
from sb3_deco.common.agent.stacked_update import stacking_obstacle
from tests.conftest import TinyTeamEnv, make_team

#: 2 envs x 16 steps = 32 samples: four minibatches of 8 per epoch, three epochs, three agents.
SETTINGS = dict(n_envs=2, n_steps=16, batch_size=8, n_epochs=3, seed=0, learning_rate=3e-3)
MINIBATCHES = 4
team = functools.partial(make_team, QDeco, graph=nx.cycle_graph(3), **SETTINGS)


@pytest.fixture
def steps(monkeypatch):
    """Each optimiser step the loop takes: the minibatches' class."""
    seen: list[str] = []
    step = update_loop._step

    def counting(batches, loss, max_grad_norm, critic_only):
        seen.append(type(batches).__name__)
        return step(batches, loss, max_grad_norm, critic_only)

    monkeypatch.setattr(update_loop, "_step", counting)
    return seen


@pytest.fixture
def logged(monkeypatch):
    """Every ``train/approx_kl`` a logger records."""
    values: list[float] = []
    record = Logger.record

    def spying(self, key, value, exclude=None):
        if key == "train/approx_kl":
            values.append(value)
        return record(self, key, value, exclude)

    monkeypatch.setattr(Logger, "record", spying)
    return values


def test_without_target_kl_every_epoch_and_minibatch_takes_its_step(one_torch_thread, steps, logged):
    trained = team(config={"stack_agents": False})
    trained.learn(32)
    assert steps == ["AgentMinibatches"] * (3 * SETTINGS["n_epochs"] * MINIBATCHES)
    assert [m._n_updates for m in trained.models.values()] == [SETTINGS["n_epochs"]] * 3
    # Logged as SB3 logs it, also without a target: the mean over the last epoch, > 0 once the policy moved.
    assert len(logged) == 3 and all(0 < v < 1 for v in logged)


@pytest.mark.parametrize("stack", [False, True])
def test_a_tiny_target_kl_stops_every_agent_after_its_first_step(one_torch_thread, steps, logged, stack):
    # The first minibatch's KL is 0 (the policy that collected the rollout): it steps; the second exceeds the bound.
    trained = team(target_kl=1e-9, config={"stack_agents": stack})
    trained.learn(32)
    assert steps == (["StackedMinibatches"] if stack else ["AgentMinibatches"] * 3)
    assert [m._n_updates for m in trained.models.values()] == [1, 1, 1]  # one epoch begun
    # The KL of the epoch run: its two minibatches, the second over 1.5 * target_kl.
    assert len(logged) == 3 and all(v > 1.5e-9 / 2 for v in logged)


#: Each agent's bound 1.5 * target_kl = 6e-4 on this team (its own random streams, so that an agent's minibatch
#: orders do not depend on when the others stop): agent_0 never exceeds it, agent_1 does in epoch 0, agent_2 in
#: epoch 1 (their KLs: 5.8e-4 at most, 6.7e-4 at minibatch 3, 1.2e-3 at minibatch 4).
MIXED_TARGET = 4e-4


def _own_streams_team(stack: bool, target_kl: float | None = MIXED_TARGET) -> DecoTeam:
    return team(target_kl=target_kl, config={"stack_agents": stack, "rng_streams": "agent"})


def test_stacked_and_per_agent_updates_stop_the_same_agents_at_the_same_step(one_torch_thread, steps):
    per_agent = _own_streams_team(stack=False)
    per_agent.learn(32)
    # Agent by agent: agent_0 all 12 steps, agent_1 the 3 before its stop, agent_2 the 4 of epoch 0.
    assert len(steps) == 12 + 3 + 4
    epochs = [m._n_updates for m in per_agent.models.values()]
    assert epochs == [3, 1, 2]
    steps.clear()
    stacked = _own_streams_team(stack=True)
    stacked.learn(32)
    assert steps == ["StackedMinibatches"] * 12  # one step per minibatch while an agent still steps
    assert [m._n_updates for m in stacked.models.values()] == epochs
    # Each stacked agent ends where its own update ended: a stopped one is not moved by the others' later steps.
    for a, b in zip(per_agent.models.values(), stacked.models.values(), strict=True):
        for p, q in zip(a.get_parameters()["policy"].values(), b.get_parameters()["policy"].values(), strict=True):
            assert th.allclose(p, q, rtol=1e-5, atol=1e-7)
    unstopped = _own_streams_team(stack=True, target_kl=None)
    unstopped.learn(32)
    moved = [
        not all(th.equal(p, q) for p, q in zip(a.policy.parameters(), b.policy.parameters(), strict=True))
        for a, b in zip(stacked.models.values(), unstopped.models.values(), strict=True)
    ]
    assert moved == [False, True, True]  # the early stop changed the stopped agents, and only them
    # Their optimisers have now taken different numbers of steps: the next update runs agent by agent.
    assert stacking_obstacle(list(stacked.models.values())) == "optimiser states at different steps"


def test_the_early_stop_prints_as_sb3_does_where_the_learner_is_verbose(one_torch_thread, capsys):
    trained = team(target_kl=1e-9, config={"stack_agents": False})
    trained.models["agent_1"].verbose = 1
    trained.learn(32)
    out = capsys.readouterr().out
    assert out.count("Early stopping at step 0 due to reaching max kl: ") == 1 and "agent_1: Early" in out


@pytest.mark.parametrize("algo", [QDeco, VDeco, VIndependent])
def test_every_algorithm_takes_target_kl_saves_and_loads_it(one_torch_thread, tmp_path, algo):
    trained = make_team(algo, graph=nx.cycle_graph(3), target_kl=0.01, **SETTINGS)
    assert all(m.target_kl == 0.01 for m in trained.models.values())
    trained.learn(32)
    trained.save(str(tmp_path / "team"))
    loaded = DecoTeam.load(str(tmp_path / "team"), env=TinyTeamEnv)
    assert all(m.target_kl == 0.01 for m in loaded.models.values())


@pytest.mark.parametrize("bad", [0, -1, math.nan, math.inf, True, "0.01"])
def test_a_bad_target_kl_is_refused_in_one_line_that_names_it(bad):
    with pytest.raises(ValueError, match=r"^target_kl must be a number > 0, got ") as error:
        team(target_kl=bad)
    assert "\n" not in str(error.value)
