"""Faults of a team split over processes: a dead lead, a slow rank, a frozen rank, and ``raise`` through ``--spawn``."""

import datetime
import json
import os
import signal
import subprocess
import sys
import time

import networkx as nx
import numpy as np
import pytest
import torch as th
import torch.distributed as dist
from stable_baselines3.common.callbacks import BaseCallback

from sb3_deco import DecoTeam, QDeco
from sb3_deco_envs import spread
from tests.test_distributed import free_port
from tests.test_distributed import run as run_ranks

pytestmark = pytest.mark.distributed

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TRAIN = {"n_steps": 8, "batch_size": 8, "n_epochs": 1, "estimator_epochs": 1}
STEPS = 2 * 8  # two rollouts of one env copy


class MakeSpread:
    """A picklable factory (the workers are started apart)."""

    def __init__(self, n: int):
        self.n = n

    def __call__(self):
        return spread.parallel_env(N=self.n, max_cycles=10)


class SleepAtSecondRollout(BaseCallback):
    """Sleep (alive, busy elsewhere) at the start of the second rollout, before sending its first actions."""

    def __init__(self, seconds: float):
        super().__init__()
        self.seconds = seconds

    def _on_rollout_start(self) -> None:
        if self.model.num_timesteps == 8:
            time.sleep(self.seconds)

    def _on_step(self) -> bool:
        return True


def team_worker(rank, world, port, out, job):
    os.environ["MASTER_ADDR"], os.environ["MASTER_PORT"] = "127.0.0.1", str(port)
    dist.init_process_group("gloo", rank=rank, world_size=world, timeout=datetime.timedelta(seconds=60))
    from sb3_deco.common.consensus.distributed import PeerFailureError
    from sb3_deco.common.team.distributed import DistributedDecoTeam

    result: dict = {}
    start = time.time()
    try:
        team = DistributedDecoTeam(
            QDeco,
            MakeSpread(world),
            nx.Graph(job["edges"]),
            n_envs=1,
            seed=3,
            timeout=job["timeout"],
            on_peer_failure="drop",
            **TRAIN,
        )
        if rank == job.get("dies_in_last_mix"):
            mix = team.consensus.mix

            def killed_in_last_mix(vectors, rounds=None):
                # The last rollout's consensus: the neighbours see the death, the other ranks do not.
                if team.num_timesteps >= STEPS:
                    os.kill(os.getpid(), signal.SIGKILL)
                return mix(vectors, rounds)

            team.consensus.mix = killed_in_last_mix
        sleeper = SleepAtSecondRollout(job["sleep"]) if rank == job.get("sleeps") else None
        team.learn(STEPS, callback=sleeper)
        result["dead_after_learn"] = sorted(team.consensus.dead)
        result["events"] = list(team.consensus.events)
        result["params"] = {a: m.policy.state_dict() for a, m in team.models.items()}
        team.save(os.path.join(out, "team"))
        result["dead_after_save"] = sorted(team.consensus.dead)
    except PeerFailureError as exc:
        result["error"] = str(exc)
    result["seconds"] = time.time() - start
    th.save(result, os.path.join(out, f"rank{rank}.pt"))
    os._exit(0)  # do not wait for dead peers in destroy_process_group


def test_survivors_of_a_dead_lead_agree_on_the_save_and_it_loads_in_one_process(tmp_path):
    from sb3_deco.common.team.distributed import NullPolicy

    # Path graph 0 - 2 - 1, one agent per rank. Rank 0 (the lead) dies in the last consensus round: rank 2, its
    # neighbour, sees it; rank 1 has no message from it left to miss, until the save.
    job = {"edges": [(0, 2), (2, 1)], "timeout": 10.0, "dies_in_last_mix": 0}
    results = run_ranks(3, job, tmp_path, target=team_worker, wait=120)
    assert sorted(results) == [1, 2]
    assert "error" not in results[1] and "error" not in results[2]
    assert results[2]["dead_after_learn"] == [0] and results[1]["dead_after_learn"] == []
    assert results[1]["dead_after_save"] == results[2]["dead_after_save"] == [0]
    meta = json.loads((tmp_path / "team" / "team.json").read_text())
    assert meta["agents"] == ["agent_1", "agent_2"] and meta["dropped_agents"] == ["agent_0"]
    assert meta["graph_edges"] == [["agent_1", "agent_2"]] or meta["graph_edges"] == [["agent_2", "agent_1"]]
    # One process loads the survivors, the dead agent taking the null action it took since its death.
    env = MakeSpread(3)
    with pytest.raises(ValueError, match=r"fixed policies for \['agent_0'\]"):
        DecoTeam.load(str(tmp_path / "team"), env=env)
    loaded = DecoTeam.load(
        str(tmp_path / "team"), env=env, fixed_policies={"agent_0": NullPolicy(env().action_space("agent_0"))}
    )
    assert loaded.agents == ["agent_1", "agent_2"] and loaded.num_timesteps == STEPS
    for rank, agent in ((1, "agent_1"), (2, "agent_2")):
        for key, value in loaded.models[agent].policy.state_dict().items():
            assert th.equal(value, results[rank]["params"][agent][key]), (agent, key)
    stats = loaded.evaluate_episodes(1, deterministic=True, seed=0)
    assert np.isfinite(stats.returns).all()


def test_a_rank_that_sleeps_past_timeout_is_waited_for_not_dropped(tmp_path):
    # Rank 1 sleeps for twice `timeout` before sending its actions; its heartbeat goes on, so rank 0 waits.
    job = {"edges": [(0, 1)], "timeout": 3.0, "sleeps": 1, "sleep": 6.0}
    results = run_ranks(2, job, tmp_path, target=team_worker, wait=120)
    assert sorted(results) == [0, 1]
    for rank in (0, 1):
        assert "error" not in results[rank], results[rank]["error"]
        assert results[rank]["events"] == [] and results[rank]["dead_after_save"] == []
        assert results[rank]["seconds"] > 6.0  # rank 0 did wait for it
    loaded = DecoTeam.load(str(tmp_path / "team"), env=MakeSpread(2))
    assert loaded.agents == ["agent_0", "agent_1"] and loaded.num_timesteps == STEPS


def frozen_worker(rank, world, port, out, job):
    os.environ["MASTER_ADDR"], os.environ["MASTER_PORT"] = "127.0.0.1", str(port)
    dist.init_process_group("gloo", rank=rank, world_size=world, timeout=datetime.timedelta(seconds=60))
    from sb3_deco.common.consensus.distributed import DistributedConsensus, PeerFailureError

    consensus = DistributedConsensus(
        nx.complete_graph(2), ["agent_0", "agent_1"], timeout=job["timeout"], on_peer_failure="drop"
    )
    vector = {f"agent_{rank}": th.full((3,), float(rank))}
    result: dict = {}
    try:
        vector = consensus.mix(vector, rounds=2)
        if rank == 1:
            # Stop the whole process (its heartbeat too) for longer than `timeout`; a helper continues it.
            subprocess.Popen(["sh", "-c", f"sleep {job['frozen']}; kill -CONT {os.getpid()}"])
            os.kill(os.getpid(), signal.SIGSTOP)
        else:
            time.sleep(job["frozen"] + 2.0)  # the heartbeat finds rank 1 silent meanwhile
        result["mixed"] = consensus.mix(vector, rounds=2)
        result["events"] = consensus.events
    except PeerFailureError as exc:
        result["error"] = str(exc)
    th.save(result, os.path.join(out, f"rank{rank}.pt"))
    os._exit(0)


def test_a_frozen_rank_is_dropped_and_stops_instead_of_going_on_alone(tmp_path):
    results = run_ranks(2, {"timeout": 3.0, "frozen": 6.0}, tmp_path, target=frozen_worker, wait=60)
    assert sorted(results) == [0, 1]
    assert "error" not in results[0] and "dropped ['agent_1']" in results[0]["events"][0][1]
    assert "rank 1: this process did not run for more than half of timeout" in results[1].get("error", ""), results[1]


def test_spawn_with_raise_exits_non_zero_and_shows_the_error(tmp_path):
    command = [
        sys.executable,
        "examples/train_spread_distributed.py",
        *("--spawn", "2", "--on-peer-failure", "raise", "--die-rank", "1", "--die-at", "0"),
        *("--timesteps", "64", "--n-envs", "1", "--timeout", "10", "--out", str(tmp_path / "team")),
    ]
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert done.returncode == 1, done.stdout[-2000:] + done.stderr[-2000:]
    assert "PeerFailureError: rank 0: rank(s) [1] holding agent(s) ['agent_1'] died" in done.stderr, done.stderr
    assert "rank 0 exited with code 1" in done.stderr and "rank 1 was killed by --die-rank" in done.stdout
    assert not (tmp_path / "team" / "team.json").exists()


ENDS_WITHOUT_CLOSE = """
import datetime, sys, time
import networkx as nx
import torch as th
import torch.distributed as dist
from sb3_deco.common.consensus.distributed import DistributedConsensus

rank, port = int(sys.argv[1]), sys.argv[2]
address = f"tcp://127.0.0.1:{port}"
dist.init_process_group("gloo", init_method=address, rank=rank, world_size=2, timeout=datetime.timedelta(seconds=60))
consensus = DistributedConsensus(nx.complete_graph(2), ["a", "b"], timeout=2.0)
consensus.mix({"ab"[rank]: th.ones(3)}, rounds=2)
time.sleep(1.0 + rank)  # rank 0 ends first, rank 1 a second later: neither calls close() or destroy_process_group()
"""


def test_a_script_that_ends_without_close_exits_cleanly():
    # The heartbeat threads stop at interpreter exit; left inside gloo they abort the process ("terminate called").
    # Fresh interpreters, as torchrun starts them (a forked rank does not show it).
    port = str(free_port())
    ranks = [
        subprocess.Popen(
            [sys.executable, "-c", ENDS_WITHOUT_CLOSE, str(rank), port], cwd=ROOT, stderr=subprocess.PIPE, text=True
        )
        for rank in (0, 1)
    ]
    errors = [rank.communicate(timeout=120)[1] for rank in ranks]
    assert [rank.returncode for rank in ranks] == [0, 0], errors[1][-2000:]
    assert not any("terminate called" in e for e in errors), errors
