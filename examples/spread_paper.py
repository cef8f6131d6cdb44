"""The paper's Sec. 5.2 study on MPE Cooperative Spread (Fig. 6): all eight variants over several seeds.

Every variant trains with the tuned defaults of ``train_spread.py`` (2x64 networks), private rewards for Deco,
Decentral and Independent, the true team reward for Central, and a ring graph. The paper's preset (actor lr
1e-4, critic lr 2e-4, 2x64 ReLU) also runs for Q-Deco, V-Deco and their Central counterparts::

    python examples/spread_paper.py --budget 150000 --seeds 0 1 2 --jobs 2 --out results/spread_paper
    python examples/spread_paper.py --continuous ...   # Box(0, 1, (5,)) actions, as the paper ran Spread

Each run is ``train_spread.main`` (train, save, reload, evaluate on 100 paired reset seeds against the uniform
random policy). A run whose summary already exists is read back, not retrained, so an interrupted study resumes.
Writes ``spread_study.json`` (every run's numbers, per-variant medians, binned curves) and ``spread_study.png``
(team return against joint env steps, mean ± std over seeds), and prints the table.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import train_spread  # noqa: E402

VARIANTS = {
    "qdeco": "Q-Deco",
    "qcentral": "Q-Central",
    "qdecentral": "Q-Decentral",
    "qindependent": "Q-Independent",
    "vdeco": "V-Deco",
    "vcentral": "V-Central",
    "vdecentral": "V-Decentral",
    "vindependent": "V-Independent",
}
PAPER_PRESET_VARIANTS = ("qdeco", "vdeco", "qcentral", "vcentral")
N_BINS = 20


def run_dir(out: str, algo: str, preset: str, seed: int, continuous: bool) -> str:
    return os.path.join(out, "runs", f"{algo}_{preset}{'_continuous' if continuous else ''}_seed{seed}")


def curve(monitor: str, budget: int) -> list[float | None]:
    """Mean team return of the training episodes that ended in each of ``N_BINS`` equal bins of joint steps."""
    rows = np.loadtxt(monitor, delimiter=",", skiprows=2, ndmin=2)
    ends = np.cumsum(rows[:, 1])
    bins = np.minimum((ends * N_BINS / budget).astype(int), N_BINS - 1)
    return [float(rows[bins == b, 0].mean()) if (bins == b).any() else None for b in range(N_BINS)]


def one_run(job: dict) -> dict:
    """Train and evaluate one (variant, preset, seed); returns its record (read back when it exists)."""
    out = run_dir(job["out"], job["algo"], job["preset"], job["seed"], job["continuous"])
    record_path = os.path.join(out, "record.json")
    if os.path.exists(record_path):
        with open(record_path) as f:
            return json.load(f)
    args = train_spread.Args(
        algo=job["algo"],
        preset=job["preset"],
        timesteps=job["budget"],
        seed=job["seed"],
        continuous=job["continuous"],
        eval_episodes=job["eval_episodes"],
        out=out,
    )
    cpu, wall = time.process_time(), time.time()
    summary = train_spread.main(args)
    tag = train_spread.run_tag(args)
    record = {
        "variant": VARIANTS[job["algo"]],
        "algo": job["algo"],
        "preset": job["preset"],
        "seed": job["seed"],
        "budget": job["budget"],
        "continuous": job["continuous"],
        "cpu_seconds": time.process_time() - cpu,
        "wall_seconds": time.time() - wall,
        "curve": curve(os.path.join(out, f"monitor_{tag}", "team.monitor.csv"), job["budget"]),
        **{k: summary[k] for k in ("trained_mean", "random_mean", "mean_diff", "se_diff", "train_seconds")},
        "estimator_r2": float(np.mean(list(summary["estimator_r2"].values()))) if summary["estimator_r2"] else None,
    }
    with open(record_path, "w") as f:
        json.dump(record, f, indent=2)
    return record


def aggregate(records: list[dict]) -> list[dict]:
    rows = []
    for preset in ("tuned", "paper"):
        for algo, name in VARIANTS.items():
            runs = [r for r in records if r["algo"] == algo and r["preset"] == preset]
            if not runs:
                continue
            final = np.array([r["trained_mean"] for r in runs])
            gain = np.array([r["mean_diff"] for r in runs])
            r2 = [r["estimator_r2"] for r in runs if r["estimator_r2"] is not None]
            curves = np.array([[np.nan if v is None else v for v in r["curve"]] for r in runs])
            with warnings.catch_warnings():  # a bin no episode ended in (tiny budgets only) stays NaN
                warnings.simplefilter("ignore", RuntimeWarning)
                curve_mean, curve_std = np.nanmean(curves, axis=0), np.nanstd(curves, axis=0)
            rows.append(
                {
                    "variant": name,
                    "preset": preset,
                    "seeds": [r["seed"] for r in runs],
                    "final_return_median": float(np.median(final)),
                    "final_return_mean": float(final.mean()),
                    "final_return_std": float(final.std()),
                    "gain_median": float(np.median(gain)),
                    "gain_mean": float(gain.mean()),
                    "gain_min": float(gain.min()),
                    "estimator_r2_median": float(np.median(r2)) if r2 else None,
                    "curve_mean": curve_mean.tolist(),
                    "curve_std": curve_std.tolist(),
                    "cpu_seconds": float(sum(r["cpu_seconds"] for r in runs)),
                }
            )
    return rows


def plot(rows: list[dict], random_mean: float, budget: int, path: str, continuous: bool) -> None:
    x = (np.arange(N_BINS) + 0.5) * budget / N_BINS
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.8), sharey=True)
    colours = {"Deco": "tab:blue", "Central": "tab:green", "Decentral": "tab:orange", "Independent": "tab:gray"}
    for ax, family in zip(axes, ("Q", "V"), strict=True):
        for row in rows:
            if not row["variant"].startswith(family):
                continue
            kind = row["variant"].split("-", 1)[1]
            mean, std = np.array(row["curve_mean"]), np.array(row["curve_std"])
            paper = row["preset"] == "paper"
            label = row["variant"] + (" (paper lr)" if paper else "") + f", {len(row['seeds'])} seeds"
            ax.plot(x, mean, color=colours[kind], ls="--" if paper else "-", lw=2, label=label)
            if not paper:
                ax.fill_between(x, mean - std, mean + std, color=colours[kind], alpha=0.12)
        ax.axhline(random_mean, color="tab:red", ls=":", label=f"uniform random ({random_mean:.1f})")
        ax.set_title(f"{family}-variants on Spread (N=4, private rewards{', Box actions' if continuous else ''})")
        ax.set_xlabel("joint env steps")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="lower right")
    axes[0].set_ylabel("team return of training episodes (mean ± std over seeds)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--budget", type=int, default=150_000, help="joint env steps per run")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=list(VARIANTS))
    parser.add_argument("--no-paper-preset", action="store_true", help="skip the paper-lr runs")
    parser.add_argument("--continuous", action="store_true", help="Box(0, 1, (5,)) actions")
    parser.add_argument("--eval-episodes", type=int, default=100)
    parser.add_argument("--jobs", type=int, default=2, help="runs in parallel (one torch thread each)")
    parser.add_argument("--out", default="results/spread_paper")
    args = parser.parse_args()

    jobs = [
        {"algo": a, "preset": p, "seed": s}
        for p in ("tuned", "paper")
        for a in args.variants
        if p == "tuned" or (a in PAPER_PRESET_VARIANTS and not args.no_paper_preset)
        for s in args.seeds
    ]
    common = {"budget": args.budget, "continuous": args.continuous, "eval_episodes": args.eval_episodes}
    jobs = [{**j, **common, "out": args.out} for j in jobs]
    start = time.time()
    with ProcessPoolExecutor(max_workers=args.jobs, mp_context=get_context("spawn")) as pool:
        records = list(pool.map(one_run, jobs))
    wall = time.time() - start

    rows = aggregate(records)
    random_mean = float(np.mean([r["random_mean"] for r in records]))
    suffix = "_continuous" if args.continuous else ""
    result = {
        "budget": args.budget,
        "seeds": args.seeds,
        "continuous": args.continuous,
        "jobs": args.jobs,
        "wall_seconds_this_invocation": wall,
        "cpu_seconds_all_runs": float(sum(r["cpu_seconds"] for r in records)),
        "random_mean": random_mean,
        "variants": rows,
        "runs": records,
    }
    with open(os.path.join(args.out, f"spread_study{suffix}.json"), "w") as f:
        json.dump(result, f, indent=2)
    png = os.path.join(args.out, f"spread_study{suffix}.png")
    plot(rows, random_mean, args.budget, png, args.continuous)

    print()
    print(f"Spread, N=4, {args.budget} joint steps per run, seeds {args.seeds}; uniform random {random_mean:.2f}")
    print(f"{'variant':<16}{'preset':<7}{'final return':>14}{'gain (median)':>15}{'gain (min)':>12}{'R²':>7}")
    for row in rows:
        r2 = "" if row["estimator_r2_median"] is None else f"{row['estimator_r2_median']:.2f}"
        print(
            f"{row['variant']:<16}{row['preset']:<7}"
            f"{row['final_return_median']:>8.2f} ± {row['final_return_std']:<4.2f}"
            f"{row['gain_median']:>+14.2f}{row['gain_min']:>+12.2f}{r2:>7}"
        )
    cpu_min = result["cpu_seconds_all_runs"] / 60
    print(f"CPU time of all runs {cpu_min:.1f} min; this invocation {wall / 60:.1f} min wall")
    print(f"wrote {png} and spread_study{suffix}.json")


if __name__ == "__main__":
    main()
