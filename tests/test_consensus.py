"""ConsensusManager: the mixing step of line 14 of Alg. 1/2."""

import networkx as nx
import numpy as np
import pytest
import torch as th

from sb3_deco import QDeco
from sb3_deco.common.consensus import manager as consensus
from sb3_deco.common.consensus.manager import ConsensusManager, laplacian_weights, metropolis_weights, validate_weights
from sb3_deco.contrib.linear import batched_team
from sb3_deco_envs import random_mdp

AGENTS = [f"agent_{i}" for i in range(8)]

GRAPHS = {
    "ring": nx.cycle_graph(8),
    "star": nx.star_graph(7),
    "random": nx.connected_watts_strogatz_graph(8, 3, 0.5, seed=3),
    "complete": nx.complete_graph(8),
}


def _vectors(seed: int = 0, dim: int = 5) -> dict[str, th.Tensor]:
    gen = th.Generator().manual_seed(seed)
    return {a: th.randn(dim, generator=gen, dtype=th.float64) * 10 for a in AGENTS}


@pytest.mark.parametrize("name", list(GRAPHS))
@pytest.mark.parametrize("weights", ["metropolis", "laplacian"])
def test_converges_to_exact_average_and_keeps_mean(name, weights):
    manager = ConsensusManager(GRAPHS[name], AGENTS, weights=weights)
    vectors = _vectors()
    target = th.stack(list(vectors.values())).mean(0)
    for _ in range(1000):
        vectors = manager.mix(vectors)
        mean = th.stack(list(vectors.values())).mean(0)
        assert th.allclose(mean, target, atol=1e-10), "mixing must preserve the network average every round"
    for v in vectors.values():
        assert th.allclose(v, target, atol=1e-6)
    assert ConsensusManager.disagreement(vectors) < 1e-6


def test_converges_with_random_edge_drops():
    manager = ConsensusManager(GRAPHS["ring"], AGENTS, edge_drop_prob=0.3, seed=1)
    vectors = _vectors(2)
    target = th.stack(list(vectors.values())).mean(0)
    start = ConsensusManager.disagreement(vectors)
    matrices = [manager.weight_matrix() for _ in range(50)]
    assert any(not np.allclose(m, matrices[0]) for m in matrices), "C_t must vary in time"
    for m in matrices:
        validate_weights(m, manager.adjacency)
    for _ in range(600):
        vectors = manager.mix(vectors)
        assert th.allclose(th.stack(list(vectors.values())).mean(0), target, atol=1e-9)
    assert ConsensusManager.disagreement(vectors) < 1e-6 * start


def test_rounds_and_messages_only_along_edges():
    graph = nx.path_graph(4)
    manager = ConsensusManager(graph, AGENTS[:4], rounds=3)
    vectors = {a: th.tensor([float(i)]) for i, a in enumerate(AGENTS[:4])}
    mixed = manager.mix(vectors)
    # One message per direction of each edge per round.
    assert manager.communicator.messages_sent == 3 * 2 * graph.number_of_edges()
    weights = metropolis_weights(manager.adjacency)
    expected = np.linalg.matrix_power(weights, 3) @ np.arange(4.0)
    np.testing.assert_allclose([float(mixed[a]) for a in AGENTS[:4]], expected, atol=1e-6)


def test_weight_rules_are_doubly_stochastic():
    for graph in GRAPHS.values():
        adj = nx.to_numpy_array(graph, nodelist=range(8)).astype(bool)
        for w in (metropolis_weights(adj), laplacian_weights(adj)):
            validate_weights(w, adj)
            assert np.all(w >= 0)


def test_accepts_agent_name_nodes_and_user_matrix():
    graph = nx.relabel_nodes(nx.cycle_graph(4), {i: f"agent_{i}" for i in range(4)})
    ring = nx.cycle_graph(4)
    user = 0.5 * np.eye(4) + 0.25 * (nx.to_numpy_array(ring, nodelist=range(4)))
    manager = ConsensusManager(graph, AGENTS[:4], weights=user)
    mixed = manager.mix({a: th.tensor([float(i == 0)]) for i, a in enumerate(AGENTS[:4])})
    np.testing.assert_allclose([float(mixed[a]) for a in AGENTS[:4]], user @ np.array([1.0, 0, 0, 0]))


def test_bad_graphs_and_matrices_raise():
    with pytest.raises(ValueError, match="disconnected"):
        ConsensusManager(nx.empty_graph(4), AGENTS[:4])
    ConsensusManager(nx.empty_graph(4), AGENTS[:4], allow_disconnected=True)
    with pytest.raises(ValueError, match="do not match the agents"):
        ConsensusManager(nx.cycle_graph(5), AGENTS[:4])
    with pytest.raises(ValueError, match="do not match the agents"):
        ConsensusManager(nx.relabel_nodes(nx.cycle_graph(4), {0: "bob"}), AGENTS[:4])
    ring = nx.cycle_graph(4)
    with pytest.raises(ValueError, match="doubly stochastic"):
        ConsensusManager(ring, AGENTS[:4], weights=np.full((4, 4), 0.3))
    with pytest.raises(ValueError, match="not an edge"):
        ConsensusManager(ring, AGENTS[:4], weights=np.full((4, 4), 0.25))
    with pytest.raises(ValueError, match="non-negative"):
        ConsensusManager(
            ring, AGENTS[:4], weights=np.array([[2.0, -1, 0, 0], [-1, 2, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
        )
    with pytest.raises(ValueError, match="fit_blocks"):
        ConsensusManager(ring, AGENTS[:4], rounds=2, fit_blocks=3)
    assert ConsensusManager(ring, AGENTS[:4], rounds=0, fit_blocks=8).fit_blocks == 1
    with pytest.raises(ValueError, match="unknown consensus weights"):
        ConsensusManager(ring, AGENTS[:4], weights="uniform")


def test_the_disconnected_graph_error_names_what_to_pass_where():
    from sb3_deco import DecoTeam, QDeco
    from tests.conftest import TinyTeamEnv

    with pytest.raises(ValueError, match="disconnected") as error:
        DecoTeam(QDeco, lambda: TinyTeamEnv(), nx.empty_graph(3), n_steps=8, batch_size=8)
    message = str(error.value)
    assert "\n" not in message
    assert "consensus={'allow_disconnected': True}" in message and "DecoTeam" in message, message
    assert "ConsensusManager(..., allow_disconnected=True)" in message, message
    # Each piece of advice works where it says.
    team = DecoTeam(
        QDeco,
        lambda: TinyTeamEnv(),
        nx.empty_graph(3),
        consensus={"allow_disconnected": True},
        n_steps=8,
        batch_size=8,
    )
    assert team.consensus.allow_disconnected
    ConsensusManager(nx.empty_graph(3), AGENTS[:3], allow_disconnected=True)


def _counting(monkeypatch, module, name, calls):
    """Replace ``module.name`` by a wrapper that records the aggregation of each call and runs the original."""
    original = getattr(module, name)

    def wrapper(*args, **kwargs):
        calls.append(args[4] if name == "aggregate" else args[2])
        return original(*args, **kwargs)

    monkeypatch.setattr(module, name, wrapper)


def test_the_manager_and_the_linear_team_mix_with_the_one_rule(monkeypatch):
    calls: list[str] = []
    _counting(monkeypatch, consensus, "aggregate", calls)
    ConsensusManager(GRAPHS["ring"], AGENTS, rounds=3).mix(_vectors())
    assert calls == ["mean"] * 3 * len(AGENTS)  # one call per agent and round

    def linear_team(aggregation):
        env = random_mdp.parallel_env(n_agents=5, n_states=6, seed=3)
        graph = random_mdp.random_connected_graph(5, 0.5, seed=1)
        options = {"rounds": 2, "aggregation": aggregation}
        return batched_team.BatchedLinearTeam(QDeco, env, graph, 0.1, 0.1, 0.1, 0.1, consensus_kwargs=options)

    calls.clear()
    linear_team("wmsr").step()
    assert calls == ["wmsr"] * 2 * 5
    # The mean of a stacked batch is one product inside mix_stacked, the linear team's way in.
    assert batched_team.mix_stacked is consensus.mix_stacked
    calls.clear()
    _counting(monkeypatch, batched_team, "mix_stacked", calls)
    linear_team("mean").step()
    assert calls == ["mean"] * 2
