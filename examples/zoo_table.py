"""The zoo table: every env of ``tests/test_zoo.py`` at its own defaults, trained with the library's defaults.

    python examples/zoo_table.py --out results/zoo                        # every env, Q-Deco, V-Deco and IPPO, seed 0
    python examples/zoo_table.py --envs simple_spread_v4 vmas_balance --budget 2048 --eval-episodes 4 --out /tmp/z
    python examples/zoo_table.py --skip pistonball_v6_4 pistonball_v6_20 --budget 4096 --eval-episodes 10 \
        --out results/zoo                                                # the benchmarks page's table

For each env of :data:`tests.test_zoo.ZOO` (mpe2's cooperative scenarios and ``simple_adversary`` / ``simple_tag``
with fixed adversaries, ``multiwalker_v10``, ``pursuit_v6``, ``pistonball_v6`` with 4 and 20 pistons, the VMAS
scenarios) and each learner (Q-Deco, V-Deco, IPPO: ``VIndependent``, each agent PPO on its own reward), one run per
seed trains a ``DecoTeam`` with the library's defaults (``n_steps`` 128, ``estimator_buffer_size`` 100k; only
``policy="CnnPolicy"`` for pistonball's images, with ``--cnn-features``; one env copy, or VMAS's 8) on a ring over
the team's agents, for the env's budget (:data:`BUDGETS`, or ``--budget`` for all). Each run is a subprocess of its
own, so that its peak resident memory (``ru_maxrss``) is its alone. Columns: joint env steps per second of ``learn``
(wall clock, and CPU seconds), peak resident memory, and the gain of the team return ``Σ_t r̄_t`` over the uniform
random policy (the fixed agents keep their policies), paired over the same ``--eval-episodes`` reset seeds
(mean ± SE). Writes ``DIR/zoo_table.json``, ``DIR/zoo_table.md`` and ``DIR/zoo_table.png``. The JSON is the record
the benchmarks page's zoo table is rendered from: the command, the code version and machine (``run_context.py``),
and for every run its settings, the per-episode returns of the team and of the random policy with their reset
seeds, every training episode's team return and length (the learning curve), and its CPU time.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from collections import deque
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)  # the zoo's list of envs lives with its test

from run_context import run_context  # noqa: E402

from sb3_deco import QDeco, VDeco, VIndependent  # noqa: E402
from sb3_deco.common.team.evaluation import random_policy, run_episodes  # noqa: E402
from tests.test_zoo import ZOO, ZooEnv, build_team  # noqa: E402

LEARNERS = {"Q-Deco": QDeco, "V-Deco": VDeco, "IPPO": VIndependent}
#: Joint env steps per run where ``--budget`` is not given: what a few CPU-minutes buy for each env.
BUDGETS = {
    "pursuit_v6": 10_000,
    "multiwalker_v10": 50_000,
    "pistonball_v6_4": 5_000,
    "pistonball_v6_20": 1_000,
    "vmas_navigation": 20_000,
}
DEFAULT_BUDGET = 50_000
EVAL_SEED = 10_000


def library_defaults(case: ZooEnv, cnn_features: int | None) -> dict[str, Any]:
    """:return: the team settings of a run beyond the library's defaults: a CNN for image observations"""
    if case.team_kwargs.get("policy") != "CnnPolicy":
        return {}
    features = {"features_extractor_kwargs": {"features_dim": cnn_features}} if cnn_features is not None else None
    return {"policy": "CnnPolicy", "policy_kwargs": features}


def run_one(name: str, learner: str, seed: int, budget: int, eval_episodes: int, cnn_features: int | None) -> dict:
    """One run, in this process: train, then the paired evaluation against the random policy."""
    import torch as th

    th.set_num_threads(1)
    case = next(c for c in ZOO if c.name == name)
    case = ZooEnv(**{**case.__dict__, "algo": LEARNERS[learner]})
    settings = library_defaults(case, cnn_features)
    team = build_team(case, seed=seed, small=False, **settings)
    team.monitor.ep_info_buffer = deque()  # every training episode, not the last 100: the learning curve
    wall, cpu = time.perf_counter(), time.process_time()
    team.learn(budget)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    stats = team.evaluate_episodes(eval_episodes, deterministic=True, seed=EVAL_SEED)
    env = team._eval_env()
    sample = random_policy(env, seed=EVAL_SEED)
    fixed = case.fixed_policies() or {}

    def random_team(obs: dict[str, Any]) -> dict[str, Any]:
        actions = sample({a: o for a, o in obs.items() if a not in fixed})
        actions.update({a: fixed[a](np.asarray(obs[a])[None])[0] for a in fixed if a in obs})
        return actions

    baseline = run_episodes(env, random_team, eval_episodes, EVAL_SEED, team_agents=team.agents)
    gain = np.asarray(stats.returns) - np.asarray(baseline.returns)
    return {
        "env": name,
        "learner": learner,
        "seed": seed,
        "budget": team.num_timesteps,
        "agents": len(team.agents),
        "wall_s": wall,
        "cpu_s": cpu,
        "steps_per_s": team.num_timesteps / wall,
        "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
        "team_return": float(np.mean(stats.returns)),
        "random_return": float(np.mean(baseline.returns)),
        "gain": float(gain.mean()),
        "gain_se": float(gain.std(ddof=1) / np.sqrt(len(gain))) if len(gain) > 1 else float("nan"),
        "eval_episodes": eval_episodes,
        "cnn_features": cnn_features if case.team_kwargs.get("policy") == "CnnPolicy" else None,
        "n_envs": case.n_envs,
        "team_settings": settings,
        "eval_reset_seeds": [EVAL_SEED + k for k in range(eval_episodes)],
        "random_policy_seed": EVAL_SEED,
        "episode_returns": np.asarray(stats.returns).tolist(),
        "random_returns": np.asarray(baseline.returns).tolist(),
        "training_episodes": {
            "return": [e["r"] for e in team.ep_info_buffer],
            "length": [e["l"] for e in team.ep_info_buffer],
        },
        "process_cpu_s": time.process_time(),  # the worker's whole life: imports, build, training, evaluation
    }


def run_in_subprocess(args: argparse.Namespace, name: str, learner: str, seed: int, budget: int) -> dict:
    command = [sys.executable, os.path.abspath(__file__), "--worker", json.dumps([name, learner, seed, budget])]
    command += ["--eval-episodes", str(args.eval_episodes)]
    if args.cnn_features is not None:
        command += ["--cnn-features", str(args.cnn_features)]
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        tail = done.stderr.strip().splitlines()[-1:] or ["no output"]
        return {"env": name, "learner": learner, "seed": seed, "budget": budget, "error": tail[0]}
    return json.loads(done.stdout.strip().splitlines()[-1])


def markdown(rows: list[dict]) -> str:
    lines = [
        "| env | learner | agents | joint steps | joint steps/s | CPU s | peak RSS (GiB) | gain over random (± SE) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['env']} | {r['learner']} | | {r['budget']} | | | | failed: {r['error']} |")
            continue
        lines.append(
            f"| {r['env']} | {r['learner']} (seed {r['seed']}) | {r['agents']} | {r['budget']:,} | "
            f"{r['steps_per_s']:,.{0 if r['steps_per_s'] >= 10 else 2}f} | {r['cpu_s']:,.0f} | "
            f"{r['peak_rss_gib']:.2f} | "
            f"{r['gain']:+.2f} ± {r['gain_se']:.2f} |"
        )
    return "\n".join(lines)


def plot(rows: list[dict], path: str) -> None:
    ok = [r for r in rows if "error" not in r]
    envs = list(dict.fromkeys(r["env"] for r in ok))
    fig, axes = plt.subplots(1, 2, figsize=(14, max(4, 0.35 * len(envs) + 1.5)), sharey=True)
    height = 0.8 / len(LEARNERS)
    for j, learner in enumerate(LEARNERS):
        for ax, key, err in ((axes[0], "gain", "gain_se"), (axes[1], "steps_per_s", None)):
            values, errors = [], []
            for env in envs:
                mine = [r for r in ok if r["env"] == env and r["learner"] == learner]
                values.append(np.mean([r[key] for r in mine]) if mine else np.nan)
                errors.append(np.mean([r[err] for r in mine]) if mine and err else 0.0)
            ax.barh(np.arange(len(envs)) + j * height, values, height, xerr=errors if err else None, label=learner)
    axes[0].axvline(0, color="k", lw=0.8)
    axes[0].set_xlabel("gain of the team return over the random policy (paired, ± SE)")
    axes[1].set_xlabel("joint env steps per second of learn()")
    axes[1].set_xscale("log")
    axes[0].set_yticks(np.arange(len(envs)) + 0.4 - height / 2, envs)
    axes[0].invert_yaxis()
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="*", help=f"a subset of {[c.name for c in ZOO]}")
    parser.add_argument("--skip", nargs="*", default=[], help="envs to leave out")
    parser.add_argument("--learners", nargs="*", default=list(LEARNERS), help=f"a subset of {list(LEARNERS)}")
    parser.add_argument("--seeds", nargs="*", type=int, default=[0])
    parser.add_argument("--budget", type=int, help="joint env steps of every run (default: BUDGETS, else 50k)")
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--cnn-features", type=int, help="features_dim of pistonball's CNN (default: NatureCNN's 512)")
    parser.add_argument("--out", default="results/zoo")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        name, learner, seed, budget = json.loads(args.worker)
        print(json.dumps(run_one(name, learner, seed, budget, args.eval_episodes, args.cnn_features)))
        return
    names = [name for name in args.envs or [c.name for c in ZOO] if name not in args.skip]
    unknown = sorted((set(names) | set(args.skip)) - {c.name for c in ZOO}) + sorted(set(args.learners) - set(LEARNERS))
    if unknown:
        parser.error(f"unknown env or learner {unknown}")
    os.makedirs(args.out, exist_ok=True)
    rows = []
    for name in names:
        budget = args.budget or BUDGETS.get(name, DEFAULT_BUDGET)
        for learner in args.learners:
            for seed in args.seeds:
                row = run_in_subprocess(args, name, learner, seed, budget)
                rows.append(row)
                print(markdown([row]).splitlines()[-1], flush=True)
    table = markdown(rows)
    command = " ".join(["python", "examples/zoo_table.py", *sys.argv[1:]])
    total_cpu = sum(r.get("cpu_s", 0.0) for r in rows)
    with open(os.path.join(args.out, "zoo_table.json"), "w") as f:
        json.dump({"command": command, **run_context(), "cpu_s_total": total_cpu, "runs": rows}, f, indent=2)
    with open(os.path.join(args.out, "zoo_table.md"), "w") as f:
        f.write(f"`{command}` ({total_cpu / 60:.1f} CPU-minutes of training)\n\n{table}\n")
    plot(rows, os.path.join(args.out, "zoo_table.png"))
    print(f"\n{table}\n\n{total_cpu / 60:.1f} CPU-minutes of training; wrote {args.out}/zoo_table.{{json,md,png}}")


if __name__ == "__main__":
    main()
