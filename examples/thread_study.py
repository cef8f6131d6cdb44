"""What a second torch thread buys a team's ``learn``, alone on the machine and beside a second run.

    python examples/thread_study.py                        # about 12 minutes on 2 cores
    python examples/thread_study.py --budget 1024 --repeats 1   # a smoke run

``TeamConfig(torch_threads=1)`` (the default) runs ``learn`` on one torch thread; ``torch_threads=None`` leaves torch
its own count (one per core). The learners are ``make bench``'s Q-Deco rows (Spread N=4, T=30, 8 copies,
``n_steps`` 128, 10 epochs, minibatches of 256 per agent): Discrete actions on mpe2 copies, the paper's Box setting,
and the batched ``VectorSpread``. Each run is a fresh process. *Alone*: one run on the machine. *Beside a second
run*: two runs of the same setting at once, as when two seeds train side by side; their median is reported.
Columns: seconds of the whole ``learn``, of collection (acting, stepping, storing), of the rollout ends (estimator
fits, consensus, advantages) and of the actor-critic update, medians over the repeats (alternated), and the
ratio of the whole ``learn`` with torch's own threads to one thread (below 1: faster). Writes
``DIR/thread_study.json`` and ``DIR/thread_study.png``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import networkx as nx  # noqa: E402
import numpy as np  # noqa: E402
import torch as th  # noqa: E402

LEARNERS = ("Q-Deco", "Q-Deco, Box", "Q-Deco, batched env")
SETTINGS = {"one thread": 1, "torch's own": None}
CONDITIONS = ("alone", "beside a second run")


def learn_once(learner: str, threads: int | None, budget: int, seed: int) -> dict[str, float]:
    """:return: one Q-Deco ``learn`` of ``budget`` joint steps, timed by phase (runs in a worker process)"""
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from benchmark_spread import BATCH_PER_AGENT, EPOCHS, MAX_CYCLES, N_AGENTS, N_STEPS, Timer, make_box_env, make_env

    from sb3_deco import DecoTeam, QDeco
    from sb3_deco_envs.spread_vec import VectorSpread

    env: Any = {"Q-Deco": make_env, "Q-Deco, Box": make_box_env}.get(learner)
    if env is None:
        env = VectorSpread(num_envs=8, N=N_AGENTS, max_cycles=MAX_CYCLES)
    team = DecoTeam(QDeco, env, nx.cycle_graph(N_AGENTS), n_envs=8, seed=seed, n_steps=N_STEPS, n_epochs=EPOCHS,
                    batch_size=BATCH_PER_AGENT, config={"torch_threads": threads})  # fmt: skip
    loop = team.loop
    collect, ends, update = Timer(loop, "collect_rollout"), Timer(loop, "end_rollout"), Timer(loop, "train_agents")
    start = time.perf_counter()
    team.learn(budget)
    seconds = time.perf_counter() - start
    team.close()
    return {
        "learn": seconds,
        "collection": collect.seconds - ends.seconds,  # the rollout ends run inside collect_rollout
        "rollout ends": ends.seconds,
        "update": update.seconds,
        "threads": th.get_num_threads() if threads is None else threads,
    }


def launch(learner: str, setting: str, budget: int, seed: int) -> subprocess.Popen:
    code = ["--worker", learner, setting, str(budget), str(seed)]
    return subprocess.Popen([sys.executable, os.path.abspath(__file__), *code], stdout=subprocess.PIPE, text=True)


def finished(process: subprocess.Popen) -> dict[str, float]:
    out, _ = process.communicate()
    if process.returncode != 0:
        raise RuntimeError(f"a worker failed (exit {process.returncode})")
    return json.loads(out.strip().splitlines()[-1])


def main(
    budget: int, repeats: int, out: str, learners: tuple[str, ...] = LEARNERS, conditions: tuple[str, ...] = CONDITIONS
) -> dict:
    runs: dict[str, list[dict]] = {}
    cells = [(lr, s, c) for c in conditions for lr in learners for s in SETTINGS]
    for r in range(repeats):
        # Odd repeats run each pair of settings in the other order, so that drifts in load hit both alike.
        for learner, setting, condition in (
            cells if r % 2 == 0 else [c for pair in zip(cells[1::2], cells[::2], strict=True) for c in pair]
        ):
            processes = [launch(learner, setting, budget, r) for _ in range(1 if condition == "alone" else 2)]
            results = [finished(p) for p in processes]
            key = f"{learner} | {setting} | {condition}"
            runs.setdefault(key, []).extend(results)
            print(f"repeat {r}: {key:<58} learn {np.median([x['learn'] for x in results]):6.2f} s", flush=True)
    summary: dict[str, dict[str, float]] = {
        key: {phase: float(np.median([x[phase] for x in values])) for phase in values[0]}
        for key, values in runs.items()
    }
    print(f"\nQ-Deco on Spread N=4, {budget} joint steps, medians of {repeats} repeats (seconds)")
    print(
        f"{'learner':<22}{'threads':<14}{'condition':<22}{'learn':>8}{'collect':>9}{'ends':>7}{'update':>8}{'ratio':>7}"
    )
    for learner, setting, condition in sorted(cells, key=lambda c: (CONDITIONS.index(c[2]), LEARNERS.index(c[0]))):
        row = summary[f"{learner} | {setting} | {condition}"]
        one = summary[f"{learner} | one thread | {condition}"]["learn"]
        row["ratio_to_one_thread"] = row["learn"] / one
        print(
            f"{learner:<22}{setting:<14}{condition:<22}{row['learn']:>8.2f}{row['collection']:>9.2f}"
            f"{row['rollout ends']:>7.2f}{row['update']:>8.2f}{row['ratio_to_one_thread']:>7.2f}"
        )
    os.makedirs(out, exist_ok=True)
    result = {"budget": budget, "repeats": repeats, "cpu_count": os.cpu_count(), "summary": summary, "runs": runs}
    with open(os.path.join(out, "thread_study.json"), "w") as f:
        json.dump(result, f, indent=2)
    plot(summary, budget, os.path.join(out, "thread_study.png"), learners, conditions)
    print(f"wrote thread_study.json and thread_study.png to {out}")
    return result


def plot(
    summary: dict[str, dict[str, float]], budget: int, path: str, learners: tuple[str, ...], conditions: tuple[str, ...]
) -> None:
    fig, axes = plt.subplots(1, len(conditions), figsize=(6 * len(conditions), 4.5), squeeze=False)
    x = np.arange(len(learners))
    for ax, condition in zip(axes[0], conditions, strict=True):
        for k, setting in enumerate(SETTINGS):
            rows = [summary[f"{lr} | {setting} | {condition}"] for lr in learners]
            bottom = np.zeros(len(learners))
            for phase, colour in (("collection", "tab:blue"), ("rollout ends", "tab:orange"), ("update", "tab:red")):
                heights = np.array([row[phase] for row in rows])
                ax.bar(x + (k - 0.5) * 0.38, heights, 0.36, bottom=bottom, color=colour, alpha=1.0 if k == 0 else 0.5,
                       label=f"{phase}, {setting}")  # fmt: skip
                bottom += heights
        ax.set_xticks(x, learners)
        ax.set_title(f"{condition} (left bars: one thread; right: torch's own)")
        ax.set_ylabel(f"seconds per {budget} joint steps (median)")
        ax.grid(alpha=0.3, axis="y")
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        learner, setting, budget, seed = sys.argv[2:6]
        print(json.dumps(learn_once(learner, SETTINGS[setting], int(budget), int(seed))))
        sys.exit(0)
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--budget", type=int, default=4096, help="joint env steps per run")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--out", default="results/threads")
    parser.add_argument(
        "--learners", nargs="+", choices=LEARNERS, default=LEARNERS, metavar="NAME", help=f"of {LEARNERS}"
    )
    parser.add_argument("--conditions", nargs="+", choices=CONDITIONS, default=CONDITIONS, metavar="NAME")
    options = parser.parse_args()
    main(options.budget, options.repeats, options.out, tuple(options.learners), tuple(options.conditions))
