"""Time per iteration and per consensus round as the team grows from 10 to 100 agents.

    python examples/scale_agents.py                       # N = 10, 20, 50, 100; ring and random graphs; ~15 min
    python examples/scale_agents.py --sizes 10 20 --iterations 3 --learn-steps 0   # a smoke run

The env is :class:`sb3_deco_envs.factored_mdp.FactoredNetworkedMDP` (nothing in it enumerates joint actions),
the learner Q-Deco with the library's defaults except a short rollout (``n_steps`` 32, one env copy, 2 epochs). For
each size, graph (a ring, or a random connected graph of mean degree about 4) and estimator (the paper's joint-action
``R(s, a; λ)``, or ``estimator_kappa=1``: own action and the mean of the 1-hop neighbours'), it reports the median
wall time of one iteration (a rollout of 32 joint steps, the estimator fits, one consensus round, every agent's
update) and of one consensus round alone, the estimator's size, and the growth from the smallest to the largest
team (as a ratio, and as the fitted exponent of ``time ∝ N^k``). ``--learn-steps`` then trains both estimators
at ``--learn-size`` agents on the ring and reports the average team reward of the last quarter against the first
iteration's and a uniform random policy's. Writes ``DIR/scale_agents.json`` and ``DIR/scale_agents.png``; the
JSON is the record the benchmarks page renders its tables from: the settings, the code version and machine
(``run_context.py``), every timed iteration and consensus round, the learning runs' mean team reward per
iteration (their learning curves), and the CPU time.

    python examples/scale_agents.py --iterations 10 --out results/scale_agents   # the benchmarks page's record
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import networkx as nx  # noqa: E402
import numpy as np  # noqa: E402
import torch as th  # noqa: E402

from sb3_deco import DecoTeam, QDeco  # noqa: E402
from sb3_deco_envs.factored_mdp import FactoredNetworkedMDP  # noqa: E402
from sb3_deco_envs.random_mdp import random_connected_graph  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from run_context import run_context  # noqa: E402

ESTIMATORS: dict[str, int | None] = {"joint": None, "kappa=1": 1}
TRAIN = {"n_steps": 32, "batch_size": 32, "n_epochs": 2}


def make_graph(kind: str, n: int, seed: int) -> nx.Graph:
    """:return: the ring, or a random connected graph of mean degree about 4"""
    if kind == "ring":
        return nx.cycle_graph(n)
    return random_connected_graph(n, min(1.0, 4.0 / (n - 1)), seed=seed)


def build(n: int, graph: nx.Graph, kappa: int | None, seed: int) -> DecoTeam:
    edges = [(int(u), int(v)) for u, v in graph.edges()]
    make = lambda: FactoredNetworkedMDP(n_agents=n, edges=edges, seed=seed, max_steps=100)  # noqa: E731
    return DecoTeam(QDeco, make, graph, n_envs=1, seed=seed, config={"estimator_kappa": kappa}, **TRAIN)


def time_team(team: DecoTeam, iterations: int, rounds: int) -> dict[str, Any]:
    """Median seconds per iteration (after one warm-up) and per consensus round."""
    steps = TRAIN["n_steps"]
    team.learn(steps)
    per_iteration = []
    for _ in range(iterations):
        start = time.perf_counter()
        team.learn(steps, reset_num_timesteps=False)
        per_iteration.append(time.perf_counter() - start)
    vectors = {a: m.consensus_vector() for a, m in team.models.items()}
    per_round = []
    for _ in range(rounds):
        start = time.perf_counter()
        team.consensus.mix(vectors, rounds=1)  # type: ignore[arg-type]
        per_round.append(time.perf_counter() - start)
    return {
        "iteration_s": float(np.median(per_iteration)),
        "round_s": float(np.median(per_round)),
        "iterations_s": per_iteration,
        "rounds_s": per_round,
        "estimator_params": int(next(iter(vectors.values())).numel()),
        "mean_degree": float(np.mean([d for _, d in team.team_graph.degree()])),
    }


def random_policy_reward(n: int, graph: nx.Graph, seed: int, steps: int = 3000) -> float:
    env = FactoredNetworkedMDP(n_agents=n, edges=[(int(u), int(v)) for u, v in graph.edges()], seed=seed)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    total = 0.0
    for _ in range(steps):
        _, rew, *_ = env.step({a: int(rng.integers(env.n_actions)) for a in env.possible_agents})
        total += float(np.mean(list(rew.values())))
    return total / steps


class TeamRewardRecorder:
    """A step callback that keeps ``r̄`` of every joint step (seen through the first agent)."""

    def __init__(self, rewards: list[float], first: Any):
        self.rewards, self.first = rewards, first

    def __call__(self, locals_: dict, globals_: dict) -> bool:
        if locals_["self"] is self.first:
            self.rewards.append(float(locals_["infos"][0]["team_reward"]))
        return True


def learning(n: int, steps: int, seed: int) -> dict[str, Any]:
    graph = make_graph("ring", n, seed)
    out: dict[str, Any] = {"random_policy_reward": random_policy_reward(n, graph, seed)}
    for name, kappa in ESTIMATORS.items():
        team = build(n, graph, kappa, seed)
        rewards: list[float] = []
        start = time.perf_counter()
        team.learn(steps, callback=TeamRewardRecorder(rewards, next(iter(team.models.values()))))
        quarter = max(1, len(rewards) // 4)
        per_iteration = [
            float(np.mean(rewards[k : k + TRAIN["n_steps"]])) for k in range(0, len(rewards), TRAIN["n_steps"])
        ]
        out[name] = {
            "reward_per_iteration": per_iteration,
            "first_iteration_reward": float(np.mean(rewards[: TRAIN["n_steps"]])),
            "last_quarter_reward": float(np.mean(rewards[-quarter:])),
            "seconds": time.perf_counter() - start,
            "estimator_r2": float(team.last_metrics.get("team/estimator_r2", float("nan"))),
        }
    return out


def main(args: argparse.Namespace) -> dict:
    cpu, wall = time.process_time(), time.perf_counter()
    th.set_num_threads(1)
    rows: list[dict[str, Any]] = []
    for n in args.sizes:
        for kind in ("ring", "random"):
            graph = make_graph(kind, n, args.seed)
            for name, kappa in ESTIMATORS.items():
                row = {"n_agents": n, "graph": kind, "estimator": name}
                row.update(time_team(build(n, graph, kappa, args.seed), args.iterations, args.rounds))
                rows.append(row)
                print(
                    f"N={n:<4} {kind:<7} {name:<8} iteration {row['iteration_s']:7.3f} s  consensus round "
                    f"{1e3 * row['round_s']:7.2f} ms  estimator {row['estimator_params']:>6} parameters",
                    flush=True,
                )
    smallest, largest = min(args.sizes), max(args.sizes)
    growth = {}
    print(f"\ngrowth from N={smallest} to N={largest} ({largest / smallest:.0f}x the agents):")
    for kind in ("ring", "random"):
        for name in ESTIMATORS:
            pick = {r["n_agents"]: r for r in rows if r["graph"] == kind and r["estimator"] == name}
            it = pick[largest]["iteration_s"] / pick[smallest]["iteration_s"]
            rd = pick[largest]["round_s"] / pick[smallest]["round_s"]
            # The least-squares slope of log time on log N over all sizes: 1 is linear, and less noisy than a ratio.
            ns = np.log(sorted(pick))
            exponent = float(np.polyfit(ns, np.log([pick[n]["iteration_s"] for n in sorted(pick)]), 1)[0])
            growth[f"{kind}/{name}"] = {"iteration": it, "consensus_round": rd, "iteration_exponent": exponent}
            print(f"  {kind:<7} {name:<8} iteration x{it:5.1f} (time ∝ N^{exponent:.2f})   consensus round x{rd:5.1f}")
    result: dict[str, Any] = {"args": vars(args), "rows": rows, "growth": growth}
    if args.learn_steps:
        result["learning"] = learning(args.learn_size, args.learn_steps, args.seed)
        lr = result["learning"]
        print(f"\nlearning, N={args.learn_size} ring, {args.learn_steps} joint steps (average team reward per step):")
        print(f"  uniform random policy {lr['random_policy_reward']:.3f}")
        for name in ESTIMATORS:
            r = lr[name]
            print(
                f"  {name:<8} first iteration {r['first_iteration_reward']:.3f}  last quarter "
                f"{r['last_quarter_reward']:.3f}  estimator R² {r['estimator_r2']:.2f}  ({r['seconds']:.0f} s)"
            )
    result.update(run_context())
    result["cpu_seconds"], result["wall_seconds"] = time.process_time() - cpu, time.perf_counter() - wall
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "scale_agents.json"), "w") as f:
        json.dump(result, f, indent=2)
    plot(rows, args, os.path.join(args.out, "scale_agents.png"))
    print(f"wrote scale_agents.json and scale_agents.png to {args.out}")
    return result


def plot(rows: list[dict[str, Any]], args: argparse.Namespace, path: str) -> None:
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    sizes = np.array(sorted(args.sizes), dtype=float)
    for ax, key, title in ((axes[0], "iteration_s", "one iteration"), (axes[1], "round_s", "one consensus round")):
        for kind, style in (("ring", "-"), ("random", "--")):
            for name, colour in (("joint", "tab:red"), ("kappa=1", "tab:blue")):
                ys = [r[key] for r in rows if r["graph"] == kind and r["estimator"] == name]
                ax.plot(sizes, ys, style, color=colour, marker="o", label=f"{kind}, {name}")
        first = [r[key] for r in rows if r["n_agents"] == sizes[0]]
        ax.plot(sizes, np.median(first) * sizes / sizes[0], ":", color="k", label="linear in N")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("agents N")
        ax.set_ylabel("seconds (median)")
        ax.set_title(title)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    fig.suptitle("Q-Deco on the factored networked MDP, one CPU thread", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[10, 20, 50, 100])
    parser.add_argument("--iterations", type=int, default=5, help="timed iterations per configuration")
    parser.add_argument("--rounds", type=int, default=20, help="timed consensus rounds per configuration")
    parser.add_argument("--learn-steps", type=int, default=6_400, help="joint steps of the learning comparison")
    parser.add_argument("--learn-size", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="results/scale_agents")
    main(parser.parse_args())
