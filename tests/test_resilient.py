"""Resilient aggregation: W-MSR keeps honest agents together when a neighbour broadcasts garbage."""

import networkx as nx
import numpy as np
import pytest
import torch as th

from sb3_deco import ConsensusManager, DecoTeam, QDeco
from sb3_deco.common.consensus.communicators import InProcessCommunicator
from sb3_deco.common.consensus.manager import wmsr_aggregate
from sb3_deco.contrib.linear.batched_team import BatchedLinearTeam
from sb3_deco_envs import random_mdp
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
    team = DecoTeam(QDeco, lambda: TinyTeamEnv(n_agents=4), nx.complete_graph(4), consensus=consensus, **kwargs)
    team.learn(32)
    team.save(str(tmp_path / "t"))
    loaded = DecoTeam.load(str(tmp_path / "t"), env=lambda: TinyTeamEnv(n_agents=4))
    assert (loaded.consensus.aggregation, loaded.consensus.trim) == ("wmsr", 1)


def test_bad_aggregation_is_named():
    with pytest.raises(ValueError, match=r"unknown aggregation 'median'"):
        ConsensusManager(nx.path_graph(3), ["a", "b", "c"], aggregation="median")


NON_FINITE = {"inf": np.inf, "-inf": -np.inf, "nan": np.nan}


def test_wmsr_trims_non_finite_values_first():
    # Own value 0, F = 1: a NaN ranks above every number, so it is the value trimmed above; +inf likewise, and -inf
    # is the value trimmed below.
    own = th.zeros(1, dtype=th.float64)
    cases = {
        (np.inf, -1.0): 0.0,
        (np.nan, 1.0, -1.0): 0.5,
        (-np.inf, 2.0, -1.0, 4.0): 1 / 3,
        (1.0, np.nan, -2.0, 3.0): 4 / 3,
    }
    for values, want in cases.items():
        got = wmsr_aggregate(own, th.tensor(values, dtype=th.float64)[:, None], trim=1)
        assert th.isfinite(got).all(), values
        # Each faulty value is trimmed as a huge finite one on its side would be.
        huge = np.nan_to_num(np.array(values), nan=1e300, posinf=1e300, neginf=-1e300)[:, None]
        # Sums of a few small integers, exact in any order.
        assert float(got) == wmsr_by_hand(own.numpy(), huge, 1)[0] == want, values


@pytest.mark.parametrize("trim", [1, 2])
@pytest.mark.parametrize("sent", ["inf", "-inf", "nan", "mix"])
def test_wmsr_step_stays_finite_and_inside_the_honest_range(trim, sent):
    # One step of each agent of a complete graph on 4F + 1 agents ((2F + 1)-robust), F of its neighbours faulty.
    rng = np.random.default_rng(trim)
    for _ in range(20):
        own = rng.normal(size=7)
        honest = rng.normal(size=(4 * trim - trim, 7))
        if sent == "mix":  # every coordinate a different faulty value, and different faulty agents differ
            faulty = rng.choice(list(NON_FINITE.values()), size=(trim, 7))
        else:
            faulty = np.full((trim, 7), NON_FINITE[sent])
        received = np.concatenate([honest, faulty])[rng.permutation(4 * trim)]
        got = wmsr_aggregate(th.tensor(own), th.tensor(received), trim).numpy()
        assert np.isfinite(got).all()
        values = np.vstack([own, honest])
        assert (got >= values.min(axis=0) - 1e-12).all() and (got <= values.max(axis=0) + 1e-12).all()


class NonFiniteFrom(InProcessCommunicator):
    """Agents in ``bad`` send the given non-finite value(s) in every coordinate of every message."""

    def __init__(self, bad: dict[int, np.ndarray]):
        super().__init__()
        self.bad = bad

    def send(self, src, dst, tensor):
        if src in self.bad:
            tensor = th.as_tensor(self.bad[src], dtype=tensor.dtype).expand_as(tensor)
        super().send(src, dst, tensor)


@pytest.mark.parametrize("trim", [1, 2])
@pytest.mark.parametrize("sent", ["inf", "-inf", "nan", "mix"])
def test_wmsr_team_with_non_finite_broadcasters_agrees_inside_the_honest_range(trim, sent):
    n = 4 * trim + 1  # K_n is ceil(n / 2)-robust: (2F + 1)-robust
    agents = [f"a{i}" for i in range(n)]
    rng = np.random.default_rng(10 + trim)
    mixes = [np.inf, -np.inf, np.nan]
    bad = {
        n - 1 - k: np.array([mixes[(k + c) % 3] for c in range(6)]) if sent == "mix" else np.array(NON_FINITE[sent])
        for k in range(trim)
    }
    manager = ConsensusManager(
        nx.complete_graph(n), agents, rounds=40, aggregation="wmsr", trim=trim, communicator=NonFiniteFrom(bad)
    )
    start = {a: th.tensor(rng.normal(size=6)) for a in agents}
    honest = np.stack([start[a].numpy() for i, a in enumerate(agents) if i not in bad])
    mixed = manager.mix(start)
    final = np.stack([mixed[a].numpy() for i, a in enumerate(agents) if i not in bad])
    assert np.isfinite(final).all()
    assert (final >= honest.min(axis=0) - 1e-9).all() and (final <= honest.max(axis=0) + 1e-9).all()
    assert np.ptp(final, axis=0).max() < 1e-6


@pytest.mark.parametrize("sent", [np.inf, 1e30])
def test_the_batched_linear_team_trims_an_inf_and_a_huge_neighbour(sent):
    # K5 is 3-robust, so W-MSR with F = 1 keeps agents 0-3 inside their range whatever agent 4 holds.
    env = random_mdp.parallel_env(n_agents=5, n_states=6, seed=3)
    wmsr = {"aggregation": "wmsr", "trim": 1}
    team = BatchedLinearTeam(QDeco, env, nx.complete_graph(5), 0.1, 0.1, 0.1, 0.1, consensus_kwargs=wmsr)
    assert team.lam is not None
    rng = np.random.default_rng(0)
    with th.no_grad():
        team.lam.copy_(th.as_tensor(rng.normal(size=team.lam.shape)))
        team.lam[4] = sent
    team.mu = th.as_tensor(rng.normal(size=5), dtype=th.float32)
    team.mu[4] = -sent
    honest = th.cat([team.lam, team.mu[:, None]], dim=1)[:4].detach().clone()
    team._mix()  # one consensus round of [λ, μ]
    mixed = th.cat([team.lam, team.mu[:, None]], dim=1)[:4].detach()
    assert th.isfinite(mixed).all()
    assert (mixed >= honest.min(dim=0).values - 1e-6).all() and (mixed <= honest.max(dim=0).values + 1e-6).all()
    assert not th.equal(mixed, honest), "the round moved the honest agents"
