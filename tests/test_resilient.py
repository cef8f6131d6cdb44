"""Resilient aggregation (issue 10): W-MSR keeps honest agents together when a neighbour broadcasts garbage."""

import networkx as nx
import numpy as np
import pytest
import torch as th

from sb3_deco import ConsensusManager, DecoTeam, QDeco
from sb3_deco.common.communicators import InProcessCommunicator
from sb3_deco.common.consensus import wmsr_aggregate
from tests.conftest import TinyTeamEnv


def wmsr_by_hand(own, received, trim):
    out = np.empty_like(own)
    for c in range(own.size):
        values = sorted(received[:, c])
        above = [v for v in values if v > own[c]]
        below = [v for v in values if v < own[c]]
        equal = [v for v in values if v == own[c]]
        kept = below[min(trim, len(below)) :] + equal + above[: len(above) - min(trim, len(above))]
        out[c] = (own[c] + sum(kept)) / (1 + len(kept))
    return out


@pytest.mark.parametrize("trim", [0, 1, 2])
def test_wmsr_matches_the_rule_coordinate_by_coordinate(trim):
    rng = np.random.default_rng(trim)
    own = rng.normal(size=6)
    received = rng.normal(size=(5, 6))
    received[1, 2] = own[2]  # a tie with the own value is kept
    got = wmsr_aggregate(th.tensor(own), th.tensor(received), trim).numpy()
    np.testing.assert_allclose(got, wmsr_by_hand(own, received, trim), atol=1e-12)
    if trim == 0:
        np.testing.assert_allclose(got, (own + received.sum(axis=0)) / 6, atol=1e-12)


class GarbageFrom(InProcessCommunicator):
    """Every message agent ``bad`` sends is a large constant vector (a faulty or adversarial agent)."""

    def __init__(self, bad: int, value: float = 1e3):
        super().__init__()
        self.bad, self.value = bad, value

    def send(self, src, dst, tensor):
        super().send(src, dst, th.full_like(tensor, self.value) if src == self.bad else tensor)


@pytest.mark.parametrize("aggregation", ["mean", "wmsr"])
def test_one_garbage_broadcaster(aggregation):
    agents = [f"a{i}" for i in range(5)]
    manager = ConsensusManager(
        nx.complete_graph(5), agents, rounds=50, aggregation=aggregation, trim=1, communicator=GarbageFrom(bad=4)
    )
    rng = np.random.default_rng(0)
    start = {a: th.tensor(rng.normal(size=8)) for a in agents}
    honest = np.stack([start[a].numpy() for a in agents[:4]])
    mixed = manager.mix(start)
    final = np.stack([mixed[a].numpy() for a in agents[:4]])
    if aggregation == "mean":
        # Plain averaging is pulled towards the garbage.
        assert np.abs(final).min() > 100
    else:
        # The stated bound: every honest agent stays in the range of the honest agents' initial values, coordinate
        # by coordinate (K5 is 3-robust, so F = 1 faulty neighbour is tolerated), and they agree.
        assert (final >= honest.min(axis=0) - 1e-9).all() and (final <= honest.max(axis=0) + 1e-9).all()
        assert np.ptp(final, axis=0).max() < 1e-6


def test_a_team_trains_saves_and_loads_with_wmsr(tmp_path):
    kwargs = dict(n_envs=2, n_steps=8, batch_size=16, estimator_batch_size=16)
    consensus = {"aggregation": "wmsr", "trim": 1, "rounds": 3}
    team = DecoTeam(QDeco, lambda: TinyTeamEnv(n_agents=4), nx.complete_graph(4), consensus_kwargs=consensus, **kwargs)
    team.learn(32)
    team.save(str(tmp_path / "t"))
    loaded = DecoTeam.load(str(tmp_path / "t"), env=lambda: TinyTeamEnv(n_agents=4))
    assert (loaded.consensus.aggregation, loaded.consensus.trim) == ("wmsr", 1)


def test_bad_aggregation_is_named():
    with pytest.raises(ValueError, match=r"unknown aggregation 'median'"):
        ConsensusManager(nx.path_graph(3), ["a", "b", "c"], aggregation="median")
