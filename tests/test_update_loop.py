"""The actor-critic update is one loop: the per-agent and the stacked paths step through the same function."""

from __future__ import annotations

import networkx as nx
import pytest

import sb3_deco.common.agent.update_loop as update_loop
from sb3_deco import DecoTeam, QDeco

#: 2 envs x 16 steps = 32 samples: two minibatches of 16 per epoch, two epochs, three agents.
SETTINGS = dict(n_envs=2, n_steps=16, batch_size=16, n_epochs=2, seed=0)


@pytest.fixture
def steps(monkeypatch):
    """Each optimiser step the loop takes: which minibatches, the loss's shape, whether critic-only."""
    seen: list[tuple[str, tuple[int, ...], bool]] = []
    step = update_loop._step

    def counting(batches, loss, max_grad_norm, critic_only):
        seen.append((type(batches).__name__, tuple(loss.shape), critic_only))
        return step(batches, loss, max_grad_norm, critic_only)

    monkeypatch.setattr(update_loop, "_step", counting)
    return seen


def test_the_stacked_update_runs_the_loop_once_for_all_agents(tiny_env, one_torch_thread, steps):
    team = DecoTeam(QDeco, tiny_env(), nx.cycle_graph(3), **SETTINGS)
    team.learn(32)
    # One step for all three agents per minibatch, on their (3,) losses.
    assert steps == [("StackedMinibatches", (3,), False)] * 4
    assert all(model._n_updates == 2 for model in team.models.values())


def test_the_per_agent_update_and_its_critic_only_epochs_run_the_same_loop(tiny_env, one_torch_thread, steps):
    team = DecoTeam(QDeco, tiny_env(), nx.cycle_graph(3), critic_epochs=1, **SETTINGS)
    team.learn(32)
    # Agent by agent (critic-only epochs are not stacked): four actor-critic steps, then two on the critic alone.
    assert steps == ([("AgentMinibatches", (), False)] * 4 + [("AgentMinibatches", (), True)] * 2) * 3
    assert all(model._n_updates == 2 for model in team.models.values())
