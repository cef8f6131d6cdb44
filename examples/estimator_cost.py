"""What the per-agent-terms estimator costs against the paper's joint one: messages and CPU per rollout.

On the credit bed (Discrete actions, ring graph, the library's defaults but ``n_steps=64``, 8 env copies), a Q-Deco
team of each estimator form (and one on the terms whose advantage takes the step from the estimate, ``terms+step``)
trains for a few rollouts after one of warm-up, and the script records per rollout

- the CPU time of the whole ``learn()`` and of the rollout's end alone (local fits, consensus, ``r̂`` and the
  advantages), the median over ``--repeats`` teams, and the terms form's as a multiple of the joint form's;
- what crosses the graph's edges: the mixing messages (one vector per edge direction and round, counted by the
  consensus communicator) and their floats, plus for the terms form each neighbour term's parameters, counted once
  per hop they travel (a ``κ``-hop neighbour's term is relayed over ``κ`` edges).

::

    python examples/estimator_cost.py --agents 4 32 100 --out results/estimator_cost

Writes ``estimator_cost.json`` and ``.png`` to ``--out`` and prints the table.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from typing import Any

import matplotlib
import matplotlib.ticker

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import networkx as nx  # noqa: E402
import numpy as np  # noqa: E402
import torch as th  # noqa: E402

from sb3_deco import DecoTeam, EstimatorConfig, QDeco  # noqa: E402
from sb3_deco_envs.credit_bed import CreditBed  # noqa: E402

#: The learners timed: the paper's joint estimator, the per-agent terms, and the terms with the step's counterfactual
#: from the estimate (``q_advantage="estimate"``, on the decomposed critic it was run with on the bed).
FORMS = ("joint", "terms", "terms+step")
SETTINGS: dict[str, dict[str, Any]] = {
    "joint": {"estimator": EstimatorConfig(form="joint")},
    "terms": {"estimator": EstimatorConfig(form="terms")},
    "terms+step": {"estimator": EstimatorConfig(form="terms"), "q_advantage": "estimate",
                   "policy_kwargs": {"critic_architecture": "decomposed"}},
}  # fmt: skip
N_ENVS, N_STEPS = 8, 64


def edge_floats(team: DecoTeam) -> tuple[int, int]:
    """:return: the messages and floats of one rollout's term exchange (none for the joint form)"""
    graph = team.team_graph
    messages = floats = 0
    for i, model in enumerate(team.models.values()):
        assert model.estimator is not None
        for peer in model.estimator.peers:
            hops = nx.shortest_path_length(graph, peer.agent_index, i)
            messages += hops
            floats += hops * peer.network.parameters_vector().numel()
    return messages, floats


def measure(n_agents: int, form: str, seed: int, rollouts: int) -> dict[str, Any]:
    """:return: the CPU seconds and edge traffic per rollout of one team"""
    team = DecoTeam(QDeco, lambda: CreditBed(n_agents=n_agents), nx.cycle_graph(n_agents), n_envs=N_ENVS, seed=seed,
                    n_steps=N_STEPS, **SETTINGS[form])  # fmt: skip
    loop = team.loop
    spent = [0.0]
    end_rollout = loop.end_rollout

    def timed() -> None:
        start = time.process_time()
        end_rollout()
        spent[0] += time.process_time() - start

    loop.end_rollout = timed  # type: ignore[method-assign]
    steps = N_ENVS * N_STEPS
    team.learn(steps)  # warm-up: the first rollout allocates the replay and the optimisers' state
    spent[0] = 0.0
    sent_before = team.consensus.communicator.messages_sent
    start = time.process_time()
    team.learn(rollouts * steps, reset_num_timesteps=False)
    total = time.process_time() - start
    vector = next(iter(team.models.values())).consensus_vector()
    mixing = (team.consensus.communicator.messages_sent - sent_before) / rollouts
    term_messages, term_floats = edge_floats(team)
    return {
        "n_agents": n_agents, "form": form, "seed": seed,
        "cpu_per_rollout": total / rollouts, "end_cpu_per_rollout": spent[0] / rollouts,
        "mixing_messages": mixing, "mixing_floats": mixing * (0 if vector is None else vector.numel()),
        "term_messages": term_messages, "term_floats": term_floats,
    }  # fmt: skip


def summarise(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """:return: one row per agent count and form: medians over the repeats, and the ratios to the joint form"""
    rows = []
    for n in sorted({r["n_agents"] for r in records}):
        base: dict[str, float] = {}
        for form in FORMS:
            mine = [r for r in records if r["n_agents"] == n and r["form"] == form]
            row: dict[str, Any] = {"n_agents": n, "form": form, "repeats": len(mine)}
            for key in ("cpu_per_rollout", "end_cpu_per_rollout", "mixing_messages", "mixing_floats"):
                row[key] = float(np.median([r[key] for r in mine]))
            row["messages"] = row["mixing_messages"] + mine[0]["term_messages"]
            row["floats"] = row["mixing_floats"] + mine[0]["term_floats"]
            if form == "joint":
                base = row
            for key in ("cpu_per_rollout", "end_cpu_per_rollout", "messages", "floats"):
                row[f"{key}_ratio"] = row[key] / base[key] if base.get(key) else float("nan")
            rows.append(row)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--agents", type=int, nargs="+", default=[4, 32, 100])
    parser.add_argument("--repeats", type=int, default=3, help="teams (seeds 0, 1, ...) per agent count and form")
    parser.add_argument("--rollouts", type=int, default=3, help="timed rollouts per team, after one of warm-up")
    parser.add_argument("--out", default="results/estimator_cost")
    args = parser.parse_args()
    th.set_num_threads(1)
    os.makedirs(args.out, exist_ok=True)
    records = []
    for n in args.agents:
        for seed in range(args.repeats):
            for form in FORMS:  # interleaved, so that a slower spell of the machine hits both forms
                records.append(measure(n, form, seed, args.rollouts))
                print(f"N={n} {form} seed {seed}: {records[-1]['cpu_per_rollout']:.2f} CPU-s per rollout", flush=True)
    rows = summarise(records)
    print(f"\nper rollout ({N_ENVS} copies x {N_STEPS} steps), medians over {args.repeats} teams; x: against joint")
    print(f"{'N':>4} {'form':>10} {'CPU s':>8} {'x':>6} {'end CPU s':>10} {'x':>6} {'messages':>9} {'x':>6} "
          f"{'floats':>11} {'x':>6}")  # fmt: skip
    for r in rows:
        print(f"{r['n_agents']:>4} {r['form']:>10} {r['cpu_per_rollout']:>8.3f} {r['cpu_per_rollout_ratio']:>6.2f} "
              f"{r['end_cpu_per_rollout']:>10.3f} {r['end_cpu_per_rollout_ratio']:>6.2f} {r['messages']:>9.0f} "
              f"{r['messages_ratio']:>6.2f} {r['floats']:>11.0f} {r['floats_ratio']:>6.2f}")  # fmt: skip
    cpu = sum(r["cpu_per_rollout"] * (args.rollouts + 1) for r in records)
    path = os.path.join(args.out, "estimator_cost.json")
    with open(path, "w") as f:
        json.dump({"records": records, "rows": rows, "n_envs": N_ENVS, "n_steps": N_STEPS,
                   "rollouts": args.rollouts, "cpu_s": cpu}, f, indent=1)  # fmt: skip
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    agents = sorted({r["n_agents"] for r in rows})
    for form, colour in zip(FORMS, ("C0", "C1", "C2"), strict=True):
        mine = [r for r in rows if r["form"] == form]
        axes[0].plot(agents, [r["end_cpu_per_rollout"] for r in mine], "o-", color=colour, label=form)
        axes[1].plot(agents, [r["floats"] for r in mine], "o-", color=colour, label=form)
    axes[0].set(xscale="log", yscale="log", xlabel="agents N", ylabel="CPU s", title="rollout end, per rollout")
    axes[1].set(xscale="log", yscale="log", xlabel="agents N", ylabel="floats", title="sent over edges, per rollout")
    for ax in axes:
        ax.set_xticks(agents, [str(n) for n in agents])
        ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
        ax.legend()
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "estimator_cost.png"), dpi=110)
    print(f"\nCPU time of all teams {cpu / 60:.1f} min (approx.); wrote {path} and estimator_cost.png")


if __name__ == "__main__":
    main()
