"""Does training survive observations ×50 and rewards ×100, and what does ``normalize=True`` do?

Spread (N=4, private rewards, Discrete actions) on the vectorised env, the tuned preset of
``examples/train_spread.py``, four settings per seed:

- ``plain``: the env as shipped, library defaults (no normalisation);
- ``plain+normalize``: the same with ``normalize=True``;
- ``scaled``: every observation ×50 and every reward ×100, library defaults (the estimator's clipped SGD step);
- ``scaled+normalize``: the scaled env with ``normalize=True``.

Each trained team is evaluated on mpe2's unscaled Spread (its observations scaled on the way in for the scaled
runs) over 100 reset seeds, paired against the uniform random policy on the same seeds; returns are in the
shipped env's units. Each run's record keeps its settings, seed, code version (git commit), the 100 evaluation
returns of the trained team and of random (episode ``k`` is reset with seed ``EVAL_SEED + k``), its learning curve
and its CPU seconds. Writes ``scale_study.json`` and ``scale_study.png`` to ``--out``, and with ``--record`` the
study JSON gzip-compressed, for ``docs/studies/data`` (``examples/scale_tables.py`` renders the docs' tables)::

    python examples/scale_study.py --budget 100000 --seeds 0 1 --jobs 2 \
        --record docs/studies/data/scale_study.json.gz
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import networkx as nx  # noqa: E402
import numpy as np  # noqa: E402
import torch as th  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import train_spread  # noqa: E402
from study_records import write_json  # noqa: E402
from tune_spread import code_version  # noqa: E402

from sb3_deco import DecoTeam  # noqa: E402
from sb3_deco.common.team.evaluation import random_policy, run_episodes  # noqa: E402
from sb3_deco_envs.spread import PrivateSpread  # noqa: E402
from sb3_deco_envs.spread_vec import VectorSpread  # noqa: E402

SETTINGS = {
    "plain": (1.0, 1.0, False),
    "plain+normalize": (1.0, 1.0, True),
    "scaled": (50.0, 100.0, False),
    "scaled+normalize": (50.0, 100.0, True),
}
EVAL_SEED = 10_000
#: Bins of the learning curve: the mean training return of the episodes ending in each.
N_BINS = 20


class ScaledVectorSpread(VectorSpread):
    """VectorSpread with observations ×``obs_scale`` and rewards ×``reward_scale`` (infos keep the raw score)."""

    def __init__(self, obs_scale: float, reward_scale: float, **kwargs: Any):
        super().__init__(**kwargs)
        self.obs_scale, self.reward_scale = obs_scale, reward_scale

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        obs, infos = super().reset(seed=seed, options=options)
        return {a: o * self.obs_scale for a, o in obs.items()}, infos

    def step(self, actions: dict) -> tuple[dict, dict, dict, dict, dict]:
        obs, rewards, terms, truncs, infos = super().step(actions)
        obs = {a: o * self.obs_scale for a, o in obs.items()}
        return obs, {a: r * self.reward_scale for a, r in rewards.items()}, terms, truncs, infos


def record_path(job: dict) -> str:
    return os.path.join(job["out"], "runs", f"{job['algo']}_{job['setting']}_seed{job['seed']}_{job['budget']}.json")


def curve(monitor: str, budget: int, reward_scale: float) -> list[float | None]:
    """:return: the mean training return, in the shipped env's units, of the episodes ending in each of N_BINS bins"""
    with open(monitor) as f:
        lines = f.read().splitlines()[2:]  # a JSON header line, then the column names
    if not lines:  # no training episode ended (tiny budgets)
        return [None] * N_BINS
    rows = np.array([[float(x) for x in line.split(",")] for line in lines], ndmin=2)
    bins = np.minimum((np.cumsum(rows[:, 1]) * N_BINS / budget).astype(int), N_BINS - 1)
    return [float(rows[bins == b, 0].mean() / reward_scale) if (bins == b).any() else None for b in range(N_BINS)]


def one_run(job: dict) -> dict:
    """Train and evaluate one (setting, seed); a run whose record exists is read back, so a study resumes."""
    if os.path.exists(record_path(job)):
        with open(record_path(job)) as f:
            record = json.load(f)
        if "code" in record:  # older records lack the evaluation returns and the curve: train those again
            return record
    th.set_num_threads(1)
    obs_scale, reward_scale, normalize = SETTINGS[job["setting"]]
    env = ScaledVectorSpread(obs_scale, reward_scale, num_envs=8, N=4, max_cycles=30)
    kwargs = dict(train_spread.PRESETS["tuned"], normalize=normalize)
    monitor_dir = record_path(job).removesuffix(".json") + "_monitor"
    team = DecoTeam(
        train_spread.ALGOS[job["algo"]],
        env,
        nx.cycle_graph(4),
        seed=job["seed"],
        config={"monitor_dir": monitor_dir},
        **kwargs,
    )
    cpu = time.process_time()
    outcome = "finished"
    try:
        team.learn(job["budget"])
    except FloatingPointError as exc:  # TrainingDivergedError
        outcome = f"diverged: {str(exc)[:160]}"
    cpu = time.process_time() - cpu
    record: dict[str, Any] = {
        **job,
        "obs_scale": obs_scale,
        "reward_scale": reward_scale,
        "normalize": normalize,
        "code": code_version(),
        "outcome": outcome,
        "cpu_seconds": cpu,
        "curve": curve(os.path.join(monitor_dir, "team.monitor.csv"), job["budget"], reward_scale),
    }
    if outcome == "finished":
        eval_env = PrivateSpread(N=4, max_cycles=30)

        def act(obs: dict) -> dict:
            return team.predict({a: o * obs_scale for a, o in obs.items()}, deterministic=False)[0]

        trained = run_episodes(eval_env, act, job["episodes"], EVAL_SEED, team_agents=team.agents).returns
        random_act = random_policy(eval_env, seed=0)
        random = run_episodes(eval_env, random_act, job["episodes"], EVAL_SEED, team_agents=team.agents).returns
        diff = np.asarray(trained) - np.asarray(random)
        record.update(
            trained_mean=float(np.mean(trained)),
            gain=float(diff.mean()),
            gain_se=float(diff.std(ddof=1) / np.sqrt(len(diff))),
            eval_seed=EVAL_SEED,
            episode_returns=[float(x) for x in trained],
            random_returns=[float(x) for x in random],
            # On the last rollout, in training units (the estimators fit normalised rewards under normalize).
            estimator_r2=float(team.last_metrics["team/estimator_r2"]),
        )
    print(json.dumps({k: v for k, v in record.items() if not k.endswith("returns")}), flush=True)
    os.makedirs(os.path.dirname(record_path(job)), exist_ok=True)
    write_json(record_path(job), record)
    return record


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", default="qdeco", choices=["qdeco", "vdeco"])
    parser.add_argument("--budget", type=int, default=100_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--settings", nargs="+", choices=list(SETTINGS), default=list(SETTINGS))
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--out", default="results/scale_study")
    parser.add_argument("--record", help="also write the study JSON here, gzip-compressed (a .json.gz to keep)")
    args = parser.parse_args()
    os.makedirs(args.out, exist_ok=True)
    jobs = [
        dict(algo=args.algo, setting=s, seed=seed, budget=args.budget, episodes=args.episodes, out=args.out)
        for seed in args.seeds
        for s in args.settings
    ]
    with ProcessPoolExecutor(args.jobs) as pool:
        records = list(pool.map(one_run, jobs))
    rows = []
    print(f"\n{args.algo}, {args.budget} joint steps, seeds {args.seeds}; returns in the shipped env's units")
    print(f"{'setting':<18} {'finished':>8} {'return':>8} {'gain vs random (mean ± SE over seeds)':>40} {'R²':>6}")
    for s in args.settings:
        runs = [r for r in records if r["setting"] == s]
        done = [r for r in runs if r["outcome"] == "finished"]
        gains = np.array([r["gain"] for r in done])
        row = {
            "setting": s,
            "finished": f"{len(done)}/{len(runs)}",
            "return": float(np.mean([r["trained_mean"] for r in done])) if done else None,
            "gain": float(gains.mean()) if done else None,
            "gain_se": float(gains.std(ddof=1) / np.sqrt(len(gains))) if len(done) > 1 else None,
            "estimator_r2": float(np.mean([r["estimator_r2"] for r in done])) if done else None,
            "cpu_seconds": float(np.sum([r["cpu_seconds"] for r in runs])),
        }
        rows.append(row)
        if done:
            se = f"± {row['gain_se']:.2f}" if row["gain_se"] is not None else ""
            print(
                f"{s:<18} {row['finished']:>8} {row['return']:>8.2f} {row['gain']:>+32.2f} {se:<7} "
                f"{row['estimator_r2']:>6.3f}"
            )
        else:
            print(f"{s:<18} {row['finished']:>8}  diverged: {runs[0]['outcome']}")
    result = {"args": vars(args), "code": code_version(), "rows": rows, "runs": records}
    write_json(os.path.join(args.out, "scale_study.json"), result)
    if args.record:
        write_json(args.record, result, compress=True, indent=None)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for i, s in enumerate(args.settings):
        gains = [r["gain"] for r in records if r["setting"] == s and r["outcome"] == "finished"]
        ax.scatter([i] * len(gains), gains, color="C0")
        if gains:
            ax.hlines(np.mean(gains), i - 0.25, i + 0.25, color="C1")
    ax.axhline(0, color="grey", lw=0.8)
    ax.set_xticks(range(len(args.settings)), args.settings)
    ax.set_ylabel("team return gain vs random")
    ax.set_title(f"{args.algo}, {args.budget // 1000}k steps (scaled: observations ×50, rewards ×100)")
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "scale_study.png"), dpi=120)
    print(f"wrote {args.out}/scale_study.json and .png")


if __name__ == "__main__":
    main()
