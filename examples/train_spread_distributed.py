"""Train MPE Cooperative Spread with the team split over processes, one agent per rank (torch.distributed).

One machine, four ranks::

    torchrun --standalone --nproc_per_node=4 examples/train_spread_distributed.py --timesteps 20000

Two machines with two ranks each (run this on both; ``HOST`` is the first machine's address, ``--out`` a folder
both can write, e.g. on a shared file system)::

    torchrun --nnodes=2 --nproc_per_node=2 --node-rank=0 --rdzv-backend=c10d --rdzv-endpoint=HOST:29500 \\
        --rdzv-id=spread examples/train_spread_distributed.py --out /shared/spread_distributed   # node-rank 1 too

Every rank steps a replica of the same seeded env and holds the learner of its own agent; the ranks exchange the
joint action at every step and parameter vectors with their graph neighbours (a ring) at consensus, never rewards
(:mod:`sb3_deco.common.team.distributed`). After training each rank saves its agent into ``--out``, the live ranks
agree on who failed and write ``team.json``; the lowest live rank loads the whole team in one process with
``DecoTeam.load`` (a dead rank's agent taking the null action, as in training after its death) and evaluates it
against the uniform random policy on the same reset seeds; it writes ``summary.json``.

**Surviving a dead rank.** torchrun's agent stops every worker when one fails (its policy is to restart the whole
group), so a run that must outlive a dead peer starts its ranks without it: ``--spawn 4`` starts four local ranks
itself, and on several machines each rank is one plain process with the standard variables::

    RANK=2 WORLD_SIZE=4 MASTER_ADDR=HOST MASTER_PORT=29500 python examples/train_spread_distributed.py ...

``--die-rank R --die-at STEPS`` kills rank R (SIGKILL) at its first rollout after STEPS joint steps, to watch
``--on-peer-failure drop`` at work: the survivors drop its edges, its agent takes the null action, and they finish::

    python examples/train_spread_distributed.py --spawn 4 --timesteps 8192 --die-rank 2 --die-at 4096

``--spawn`` exits with status 1, showing each failed rank's error, if any rank fails (with ``raise``: the survivors'
``PeerFailureError``); the rank that ``--die-rank`` kills does not count.
"""

from __future__ import annotations

import argparse
import datetime
import importlib
import json
import logging
import os
import signal
import socket
import sys
import time
import traceback
from typing import Any

import networkx as nx
import numpy as np
import torch.distributed as dist
import torch.multiprocessing as mp
from stable_baselines3.common.callbacks import BaseCallback

import sb3_deco
from sb3_deco import DecoTeam
from sb3_deco.cli import load_hyperparams
from sb3_deco.common.team.config import team_keywords
from sb3_deco.common.team.distributed import DistributedDecoTeam, NullPolicy
from sb3_deco.common.team.evaluation import random_policy, run_episodes
from sb3_deco_envs import spread
from sb3_deco_envs.spread_vec import VectorSpread

#: The algorithms whose agents can live apart (the Central ones share one critic object).
ALGOS = {
    name.lower(): getattr(sb3_deco, name)
    for name in ("QDeco", "VDeco", "QDecentral", "VDecentral", "QIndependent", "VIndependent")
}


class DieAt(BaseCallback):
    """Kill this process at the start of its first rollout after ``steps`` joint steps (a fault drill)."""

    def __init__(self, steps: int):
        super().__init__()
        self.steps = steps

    def _on_rollout_start(self) -> None:
        if self.model.num_timesteps >= self.steps:
            print(f"rank {dist.get_rank()}: killed at {self.model.num_timesteps} joint steps (--die-at)", flush=True)
            os.kill(os.getpid(), signal.SIGKILL)

    def _on_step(self) -> bool:
        return True


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", choices=ALGOS, default="qdeco")
    parser.add_argument("--timesteps", type=int, default=20_000, help="joint env steps")
    parser.add_argument("--agents", type=int, help="Spread's N (default: one agent per rank)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--n-envs", type=int, help="env copies on every rank (default: the preset's 8)")
    parser.add_argument("--env-backend", choices=["vector", "mpe2"], default="vector", help="as train_spread.py")
    parser.add_argument("--continuous", action="store_true", help="Box(0, 1, (5,)) actions, as in the paper")
    parser.add_argument("--reward-mode", choices=["private", "nearest"], default="private")
    parser.add_argument("--timeout", type=float, default=30.0, help="seconds without a heartbeat before a peer is dead")
    parser.add_argument("--on-peer-failure", choices=["raise", "drop"], default="drop")
    parser.add_argument("--aggregation", choices=["mean", "wmsr"], default="mean")
    parser.add_argument("--device", default="cpu", help="the learners' device (messages go through gloo)")
    parser.add_argument("--eval-episodes", type=int, default=50)
    parser.add_argument("--die-rank", type=int, help="fault drill: the rank to kill")
    parser.add_argument("--die-at", type=int, default=0, help="fault drill: joint steps before it dies")
    parser.add_argument("--out", default="models/spread_distributed")
    parser.add_argument("--spawn", type=int, help="start this many local ranks here instead of under torchrun")
    return parser.parse_args()


def spawn(args: argparse.Namespace) -> None:
    """
    Start ``args.spawn`` local ranks and wait for each; one that dies does not stop the others.

    :raises SystemExit: with status 1 if a rank failed (other than the one ``--die-rank`` kills)
    """
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    # On Linux the ranks fork from this process, which has only imported the libraries (no threads, no CUDA), so
    # they start without importing them again; torch.optim imports torch._dynamo at the first optimiser, so once here.
    method = "fork" if sys.platform.startswith("linux") else "spawn"
    if method == "fork":
        importlib.import_module("torch._dynamo")
    ctx = mp.start_processes(
        _spawned, args=(args.spawn, port, args), nprocs=args.spawn, join=False, start_method=method
    )
    failed = []
    for rank, process in enumerate(ctx.processes):
        process.join()
        code = process.exitcode
        if rank == args.die_rank and code == -signal.SIGKILL:
            print(f"rank {rank} was killed by --die-rank", flush=True)
        elif code:
            failed.append(f"rank {rank} exited with code {code}")
    if failed:
        sys.exit(f"{'; '.join(failed)} (the error is printed above)")


def _spawned(rank: int, world: int, port: int, args: argparse.Namespace) -> None:
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    try:
        train(args)
    except Exception:
        # torch.multiprocessing keeps the traceback for a join() that this launcher does not call: show it here.
        print(f"rank {rank} failed:\n{traceback.format_exc()}", file=sys.stderr, flush=True)
        raise


def main() -> None:
    args = parse_args()
    if args.spawn:
        spawn(args)
    else:
        train(args)


def train(args: argparse.Namespace) -> None:
    """One rank's work: init from the environment (torchrun's or ``--spawn``'s), train, save, report."""
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    # gloo carries the messages (small CPU vectors) also when the learners run on a GPU. Its timeout bounds how long a
    # rank that is alive (its heartbeat goes on) but sends nothing is waited for: a hang, not a slow rank.
    dist.init_process_group("gloo", timeout=datetime.timedelta(seconds=max(600.0, args.timeout)))
    rank, world = dist.get_rank(), dist.get_world_size()
    n_agents = args.agents or world
    env_kwargs = dict(N=n_agents, max_cycles=30, continuous_actions=args.continuous, reward_mode=args.reward_mode)
    params = load_hyperparams("spread", args.algo, None)  # the shipped tuned preset (sb3_deco/hyperparams)
    params.pop("env_kwargs", None)
    preset_envs = params.pop("n_envs", 8)
    n_envs = args.n_envs or preset_envs
    env: Any = VectorSpread(num_envs=n_envs, **env_kwargs)
    if args.env_backend == "mpe2":
        env = lambda: spread.parallel_env(**env_kwargs)  # noqa: E731
    consensus = {**params.pop("consensus", {}), "aggregation": args.aggregation}
    team = DistributedDecoTeam(
        ALGOS[args.algo],
        env,
        nx.cycle_graph(n_agents),
        n_envs=n_envs,
        seed=args.seed,
        consensus=consensus,
        timeout=args.timeout,
        on_peer_failure=args.on_peer_failure,
        verbose=1,
        device=args.device,
        **team_keywords(params),  # the preset's team: section is the config
    )
    print(f"rank {rank}/{world}: agents {list(team.models)}", flush=True)
    drill = DieAt(args.die_at) if args.die_rank == rank else None
    start = time.time()
    team.learn(args.timesteps, callback=drill, log_interval=max(1, args.timesteps // (10 * 128 * n_envs)))
    seconds = time.time() - start
    team.save(args.out)
    dropped = sorted(team.agents[i] for i in team.consensus.dead)
    if team.writes_team_file:
        report(team, args, env_kwargs, seconds, dropped)
    if dropped:
        os._exit(0)  # a dead peer would hang destroy_process_group
    team.close()  # stops the heartbeats
    dist.destroy_process_group()


def report(
    team: DistributedDecoTeam, args: argparse.Namespace, env_kwargs: dict, seconds: float, dropped: list
) -> None:
    summary: dict = {
        "algo": args.algo,
        "world_size": team.world_size,
        "joint_steps": team.num_timesteps,
        "train_seconds": round(seconds, 1),
        "dropped_agents": dropped,
        "events": [message for _, message in team.consensus.events],
        "out": args.out,
    }
    make_env = lambda: spread.parallel_env(**env_kwargs)  # noqa: E731
    # The dead ranks' agents take the null action, as they did in training from their death on.
    fixed = {agent: NullPolicy(make_env().action_space(agent)) for agent in dropped}
    loaded = DecoTeam.load(args.out, env=make_env, fixed_policies=fixed)
    stats = loaded.evaluate_episodes(args.eval_episodes, deterministic=True, seed=1000)
    baseline = run_episodes(make_env(), random_policy(make_env(), seed=1000), args.eval_episodes, 1000)
    gain = np.asarray(stats.returns) - np.asarray(baseline.returns)
    summary.update(
        team_return=float(np.mean(stats.returns)),
        random_return=float(np.mean(baseline.returns)),
        paired_gain=float(gain.mean()),
        paired_gain_se=float(gain.std(ddof=1) / np.sqrt(len(gain))),
    )
    null = f", {dropped} taking the null action" if dropped else ""
    print(
        f"loaded {args.out} in one process{null}: team return {summary['team_return']:.2f} against random "
        f"{summary['random_return']:.2f}, paired gain {summary['paired_gain']:+.2f} "
        f"± {summary['paired_gain_se']:.2f} (SE, {args.eval_episodes} episodes)",
        flush=True,
    )
    with open(os.path.join(args.out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)


if __name__ == "__main__":
    main()
