"""Throughput of the team loop on Spread, against raw mpe2 stepping measured in the same run.

    python examples/benchmark_spread.py --repeats 3 --steps 20000

Prints a table of medians over ``--repeats`` runs (joint env steps per second) and writes ``benchmark.json``.
The ratio to raw stepping is the figure to compare across machines; the absolute numbers are noisy here.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import asdict, dataclass

import networkx as nx
import numpy as np
import torch as th

from envs import spread
from sb3_deco import DecoTeam, QDeco, VDeco


@dataclass
class Args:
    steps: int = 20_000
    repeats: int = 3
    n_envs: int = 8
    out: str = "results/benchmark"


def make_env():
    return spread.parallel_env(N=4, max_cycles=30, reward_mode="private")


def raw_steps_per_second(steps: int, seed: int) -> float:
    env = make_env()
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terms, truncs, _ = env.step({a: int(rng.integers(5)) for a in env.possible_agents})
        if any(terms.values()) or any(truncs.values()):
            env.reset()
    return steps / (time.perf_counter() - start)


def team_steps_per_second(algo, steps: int, n_envs: int, seed: int) -> float:
    team = DecoTeam(
        algo,
        make_env,
        nx.cycle_graph(4),
        n_envs=n_envs,
        seed=seed,
        estimator_learning_rate=0.1,
        estimator_epochs=8,
        estimator_kwargs={"architecture": "pooled"},
        consensus_kwargs={"rounds": 40, "fit_blocks": 32},
    )
    start = time.perf_counter()
    team.learn(steps)
    return team.num_timesteps / (time.perf_counter() - start)


def main(args: Args) -> dict:
    th.set_num_threads(1)
    rows: dict[str, list[float]] = {"raw mpe2 (random actions)": [], "QDeco team learn": [], "VDeco team learn": []}
    for r in range(args.repeats):
        rows["raw mpe2 (random actions)"].append(raw_steps_per_second(args.steps, r))
        rows["QDeco team learn"].append(team_steps_per_second(QDeco, args.steps, args.n_envs, r))
        rows["VDeco team learn"].append(team_steps_per_second(VDeco, args.steps, args.n_envs, r))
    raw = float(np.median(rows["raw mpe2 (random actions)"]))
    result = {"args": asdict(args), "median_steps_per_second": {}, "ratio_to_raw": {}}
    print(f"{'what':<28} {'joint steps/s (median)':>24} {'ratio to raw':>14}")
    for name, values in rows.items():
        med = float(np.median(values))
        result["median_steps_per_second"][name] = med
        result["ratio_to_raw"][name] = med / raw
        print(f"{name:<28} {med:>24.0f} {med / raw:>14.2f}")
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "benchmark.json"), "w") as f:
        json.dump(result, f, indent=2)
    return result


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=Args.steps)
    parser.add_argument("--repeats", type=int, default=Args.repeats)
    parser.add_argument("--n-envs", type=int, default=Args.n_envs)
    parser.add_argument("--out", default=Args.out)
    main(Args(**vars(parser.parse_args())))
