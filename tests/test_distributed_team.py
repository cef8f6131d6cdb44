"""A team split over processes: the same run as in one process, faults during training, saving."""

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
from sb3_deco.baselines import QDecentral
from sb3_deco_envs import spread
from tests.test_distributed import run as run_ranks

pytestmark = pytest.mark.distributed

GRAPH = nx.cycle_graph(4)
#: A short run that still crosses episode ends (max_cycles 10 < 3 rollouts of 8 steps) and edge drops.
TRAIN = {"n_steps": 8, "batch_size": 8, "n_epochs": 2, "estimator_epochs": 2}
#: Each agent its own random streams, as a split team draws.
AGENT_STREAMS = {"rng_streams": "agent"}
STEPS = 3 * 8 * 2


class QDecoOnTheStepEstimate(QDeco):
    """Q-Deco with ``q_advantage="estimate"`` (the cases build their teams from a class and the env's settings)."""

    def __init__(self, *args, q_advantage="estimate", **kwargs):
        super().__init__(*args, q_advantage=q_advantage, **kwargs)


CASES = {
    # the paper's setting: Box actions and nearest-landmark rewards, two agents per rank
    "qdeco_box": (QDeco, {"continuous_actions": True, "reward_mode": "nearest"}, {"rounds": 3, "fit_blocks": 2}),
    # a joint critic (its bootstrap draws joint actions, exchanged too) mixed by consensus over dropping edges
    "qdecentral_discrete": (QDecentral, {"reward_mode": "private"}, {"rounds": 2, "edge_drop_prob": 0.3}),
    # the step from the estimate: its bootstrap reads a joint action drawn at the next state, exchanged as well
    "qdeco_estimate": (QDecoOnTheStepEstimate, {"reward_mode": "private"}, {"rounds": 2}),
}


class MakeSpread:
    """A picklable factory (the workers are spawned)."""

    def __init__(self, **kwargs):
        self.kwargs = kwargs

    def __call__(self):
        return spread.parallel_env(**{"N": 4, "max_cycles": 10, **self.kwargs})


def parameters(model) -> dict[str, th.Tensor]:
    out = {f"policy.{k}": v.detach().clone() for k, v in model.policy.state_dict().items()}
    if model.uses_reward_estimator:
        out.update({f"estimator.{k}": v.detach().clone() for k, v in model.reward_estimator.state_dict().items()})
    out["mu"] = th.tensor(float(model.mu))
    return out


class DieAtSecondRollout(BaseCallback):
    """Kill this process at the start of its second rollout, before it sends that rollout's first actions."""

    def _on_rollout_start(self) -> None:
        if self.model.num_timesteps == 8 * 2:
            os.kill(os.getpid(), signal.SIGKILL)

    def _on_step(self) -> bool:
        return True


def worker(rank, world, port, out, job):
    os.environ["MASTER_ADDR"], os.environ["MASTER_PORT"] = "127.0.0.1", str(port)
    dist.init_process_group("gloo", rank=rank, world_size=world, timeout=datetime.timedelta(seconds=30))
    from sb3_deco.common.consensus.distributed import PeerFailureError
    from sb3_deco.common.team.distributed import DistributedDecoTeam

    algo, env_kwargs, consensus = CASES[job["case"]]
    result: dict = {}
    start = time.time()
    try:
        team = DistributedDecoTeam(
            algo,
            MakeSpread(**env_kwargs),
            GRAPH,
            n_envs=2,
            seed=3,
            consensus=consensus,
            timeout=job.get("timeout", 20.0),
            on_peer_failure=job.get("mode", "raise"),
            config={"stack_agents": False},  # as the in-process reference: a stacked update rounds differently
            **TRAIN,
        )

        start = time.time()
        team.learn(job.get("steps", STEPS), callback=DieAtSecondRollout() if rank == job.get("dies") else None)
        result["params"] = {a: parameters(m) for a, m in team.models.items()}
        result["events"] = list(team.consensus.events)
        if job.get("settle"):
            # After the drop, consensus over the live graph: many rounds reach the survivors' average.
            vectors = {a: m.consensus_vector() for a, m in team.models.items()}
            result["before"] = vectors
            result["settled"] = team.consensus.mix(vectors, rounds=job["settle"])
        team.save(os.path.join(out, "team"))
    except PeerFailureError as exc:
        result["error"] = str(exc)
    result["seconds"] = time.time() - start
    th.save(result, os.path.join(out, f"rank{rank}.pt"))
    os._exit(0)  # do not wait for dead peers in destroy_process_group


def run(world, job, tmp_path):
    return run_ranks(world, job, tmp_path, target=worker, wait=120)


def in_process(case: str) -> DecoTeam:
    algo, env_kwargs, consensus = CASES[case]
    env = MakeSpread(**env_kwargs)
    # Agent by agent, as a rank with a single agent trains: the stacked update equals it only to rounding, and
    # a rounding difference can flip a Discrete draw.
    team = DecoTeam(
        algo, env, GRAPH, n_envs=2, seed=3, consensus=consensus, config=AGENT_STREAMS | {"stack_agents": False}, **TRAIN
    )
    return team.learn(STEPS)


@pytest.mark.parametrize(("world", "case"), [(2, "qdeco_box"), (4, "qdecentral_discrete"), (2, "qdeco_estimate")])
def test_a_split_team_repeats_the_in_process_run(world, case, tmp_path):
    results = run(world, {"case": case}, tmp_path)
    assert sorted(results) == list(range(world)), "a rank did not finish"
    got = {a: p for r in results.values() for a, p in r["params"].items()}
    reference = in_process(case)
    assert sorted(got) == reference.agents
    for agent, model in reference.models.items():
        want = parameters(model)
        assert sorted(got[agent]) == sorted(want)
        for key, value in want.items():
            np.testing.assert_allclose(got[agent][key].numpy(), value.numpy(), atol=1e-5, err_msg=f"{agent} {key}")
    # The training moved the parameters (an untrained team would match trivially).
    algo, env_kwargs, _ = CASES[case]
    fresh = parameters(DecoTeam(algo, MakeSpread(**env_kwargs), GRAPH, seed=3, **TRAIN).models["agent_0"])
    assert any(not th.allclose(fresh[k], v) for k, v in got["agent_0"].items())
    # The ranks' save is one team that loads in one process, with the same parameters.
    loaded = DecoTeam.load(str(tmp_path / "team"), env=MakeSpread(**env_kwargs), algo_class=algo)
    assert loaded.agents == reference.agents and loaded.num_timesteps == STEPS
    for agent, model in loaded.models.items():
        for key, value in parameters(model).items():
            np.testing.assert_allclose(value.numpy(), got[agent][key].numpy(), atol=0, err_msg=f"{agent} {key}")


def test_agent_streams_do_not_depend_on_what_others_draw():
    # With rng_streams="agent" a callback that draws from the global streams changes nothing.
    def noisy(locals_, globals_):
        th.rand(7), np.random.rand(3)  # noqa: NPY002
        return True

    runs = []
    for callback in (None, noisy):
        team = DecoTeam(QDeco, MakeSpread(), GRAPH, n_envs=2, seed=3, config=AGENT_STREAMS, **TRAIN)
        team.learn(16, callback=callback)
        runs.append(parameters(team.models["agent_2"]))
    for key in runs[0]:
        assert th.equal(runs[0][key], runs[1][key]), key


def test_agent_streams_are_saved_and_restored(tmp_path):
    team = DecoTeam(QDeco, MakeSpread(), GRAPH, n_envs=2, seed=3, config=AGENT_STREAMS, **TRAIN)
    team.learn(16)
    team.save(str(tmp_path / "team"))
    loaded = DecoTeam.load(str(tmp_path / "team"), env=MakeSpread())
    assert loaded.rng_streams == "agent"
    for agent, model in team.models.items():
        (torch_state, np_state), (torch_back, np_back) = model.random_state, loaded.models[agent].random_state
        assert th.equal(torch_state, torch_back)
        assert np.array_equal(np_state["state"]["key"], np_back["state"]["key"])
        assert np_state["state"]["pos"] == np_back["state"]["pos"]
    # The agents' streams differ from each other (each continues its own seed's).
    states = [m.random_state[0] for m in loaded.models.values()]
    assert not th.equal(states[0], states[1])
    with pytest.raises(ValueError, match="rng_streams must be one of"):
        DecoTeam(QDeco, MakeSpread(), GRAPH, config={"rng_streams": "shared"})


def test_a_dead_rank_stops_the_survivors_with_raise(tmp_path):
    # Three ranks: rank 0 holds agents 0 and 3, rank 2 holds agent 2.
    results = run(3, {"case": "qdecentral_discrete", "dies": 2, "mode": "raise", "timeout": 10.0}, tmp_path)
    assert sorted(results) == [0, 1]
    for rank in (0, 1):
        error = results[rank]["error"]
        assert f"rank {rank}: rank(s) [" in error and "'agent_2'" in error, error
        assert "died or did not answer" in error and "on_peer_failure='raise'" in error, error
        assert results[rank]["seconds"] < 60


def test_survivors_of_a_dead_rank_finish_with_drop(tmp_path):
    job = {"case": "qdeco_box", "dies": 1, "mode": "drop", "timeout": 10.0, "settle": 200}
    results = run(3, job, tmp_path)  # rank 1 holds agent 1 only
    assert sorted(results) == [0, 2]
    for rank in (0, 2):
        assert "error" not in results[rank]
        assert any("dropped ['agent_1']" in message for _, message in results[rank]["events"])
    # Consensus among the survivors (a path 2-3-0 once agent 1 is gone) reaches their average.
    before = {a: v for r in results.values() for a, v in r["before"].items()}
    settled = {a: v for r in results.values() for a, v in r["settled"].items()}
    assert sorted(settled) == ["agent_0", "agent_2", "agent_3"]
    average = th.stack([v.double() for v in before.values()]).mean(dim=0)
    assert float((th.stack(list(before.values())).double() - average).abs().max()) > 1e-3  # not trivially equal
    for agent, v in settled.items():
        np.testing.assert_allclose(v.double().numpy(), average.numpy(), atol=1e-5, err_msg=agent)
    # Each survivor's saved model loads on its own; the dead agent's was never written.
    for agent in ("agent_0", "agent_2", "agent_3"):
        model = QDeco.load(str(tmp_path / "team" / f"{agent}.zip"))
        assert model.num_timesteps == STEPS
    assert not (tmp_path / "team" / "agent_1.zip").exists()


def test_the_torchrun_example_trains_and_its_team_loads_in_one_process(tmp_path):
    # README's command, with two ranks and a tiny budget; the example itself loads and evaluates the saved team.
    out = tmp_path / "team"
    command = [
        os.path.join(os.path.dirname(sys.executable), "torchrun"),
        "--standalone",
        "--nproc_per_node=2",
        "examples/train_spread_distributed.py",
        *("--timesteps", "256", "--n-envs", "2", "--eval-episodes", "2", "--out", str(out)),
    ]
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    done = subprocess.run(command, cwd=root, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert "loaded" in done.stdout and "in one process" in done.stdout, done.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["joint_steps"] == 256 and summary["dropped_agents"] == []
    team = DecoTeam.load(str(out), env=MakeSpread(N=2, max_cycles=30))
    assert team.agents == ["agent_0", "agent_1"] and team.num_timesteps == 256
