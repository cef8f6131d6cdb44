"""The paper's Sec. 5.2 study on MPE Cooperative Spread (Fig. 6): all eight variants over several seeds.

Every variant trains with a preset of ``train_spread.py`` (2x64 networks), private rewards for Deco, Decentral
and Independent, the team reward ``r̄`` (the mean of the private rewards) for Central, and a ring graph::

    python examples/spread_paper.py --setting paper --budget 300000 --seeds 0 1 2 --presets tuned
    python examples/spread_paper.py --budget 150000 --seeds 0 1 2 --presets tuned   # discrete, private rewards

``--setting paper`` is Sec. 5.2 as written: Box(0, 1, (5,)) actions and ``reward_mode="nearest"`` (each agent's
distance to its closest landmark, −1 per collision). ``--presets`` picks ``tuned``, ``paper`` (actor lr 1e-4,
critic lr 2e-4, 2x64 ReLU), ``defaults`` (the library's defaults) and/or ``searched`` (each learner's best trial of
``tune_spread.py``, the file ``--hyperparams-dir/<learner>.yml``). The ``*_terms`` variants are Q-Deco and V-Deco with
the reward estimate as a sum of per-agent terms (``EstimatorConfig(form="terms")`` at that form's defaults), on
Q-Deco's and V-Deco's other hyperparameters; ``qdeco_eq5`` is Q-Deco with Eq. 5 as written (``q_advantage="critic"``),
to pair with Q-Deco's default in one study. ``qdeco_oracle`` and ``vdeco_oracle`` replace the consensus estimate
``r̂`` with the true team reward ``r̄`` (every reward is read; not a decentralised learner) at their Deco's settings,
searched included: how far any estimate of ``r̄`` could move Deco::

    python examples/spread_paper.py --budget 150000 --seeds 0 1 2 3 4 5 6 7 8 9 --presets searched \
        --variants qdeco vdeco qdeco_terms vdeco_terms qindependent vindependent qcentral qdecentral \
        --out results/spread_searched --record docs/studies/data/spread_searched.json.gz

Each run is ``train_spread.main`` (train on the vectorised Spread, save, reload, evaluate on mpe2 over 100 reset
seeds, paired against the uniform random policy and, for Box actions, the stand-still policy). All runs use the
same evaluation seeds, so variants are also compared paired: Q-Deco against Q-Central and Q-Decentral (and V
likewise), per training seed. A run whose record already exists is read back, not retrained, so an interrupted
study resumes. Writes ``spread_study<suffix>.json`` (every run, per-variant summaries, paired comparisons, binned
curves) and ``spread_study<suffix>.png`` (team return against joint env steps, mean ± std over seeds).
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
import torch as th  # noqa: E402

from sb3_deco import DecoTeam  # noqa: E402
from sb3_deco_envs import spread  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import train_spread  # noqa: E402
from study_records import write_json  # noqa: E402
from tune_spread import code_version  # noqa: E402

VARIANTS = {
    "qdeco": "Q-Deco",
    "qcentral": "Q-Central",
    "qdecentral": "Q-Decentral",
    "qindependent": "Q-Independent",
    "vdeco": "V-Deco",
    "vcentral": "V-Central",
    "vdecentral": "V-Decentral",
    "vindependent": "V-Independent",
    "qcentral_peragent": "Q-Central (per-agent critics)",
    "qdeco_oracle": "Q-Deco (oracle: critic on r̄)",
    "vdeco_oracle": "V-Deco (oracle: critic and R(s, a^i; ζ) on r̄)",
    "qdeco_terms": "Q-Deco, per-agent terms",
    "vdeco_terms": "V-Deco, per-agent terms",
    "qdeco_eq5": "Q-Deco, Eq. 5 as written",
}
#: The eight variants of the paper's comparison, the first eight above (the default); the others are ablations to ask
#: for by name.
PAPER_VARIANTS = list(VARIANTS)[:8]
PRESETS = ("tuned", "paper", "defaults", "searched")
TERMS = "_terms"
#: A variant with this suffix runs Eq. 5 as written, whatever ``--q-advantage`` says.
EQ5 = "_eq5"
#: Deco against its counterparts (and the shared Q-Central critic against per-agent ones), paired on the same
#: training and evaluation seeds.
COMPARISONS = [
    *(("qdeco", other) for other in ("qcentral", "qdecentral", "qindependent")),
    *(("vdeco", other) for other in ("vcentral", "vdecentral", "vindependent")),
    ("qcentral", "qcentral_peragent"),
    *((f"{deco}{TERMS}", deco) for deco in ("qdeco", "vdeco")),
    *((deco, "vindependent") for deco in ("qdeco", "qdeco_terms", "vdeco_terms")),
    ("qdeco", f"qdeco{EQ5}"),
    *((f"{deco}{form}", f"{deco}_oracle") for deco in ("qdeco", "vdeco") for form in ("", TERMS)),
    *((f"{deco}_oracle", "vindependent") for deco in ("qdeco", "vdeco")),
]
N_BINS = 20


def setting_suffix(continuous: bool, reward_mode: str) -> str:
    return ("_continuous" if continuous else "") + ("" if reward_mode == "private" else f"_{reward_mode}")


def run_dir(out: str, algo: str, preset: str, seed: int, continuous: bool, reward_mode: str) -> str:
    return os.path.join(out, "runs", f"{algo}_{preset}{setting_suffix(continuous, reward_mode)}_seed{seed}")


def curve(monitor: str, budget: int) -> list[float | None]:
    """Mean team return of the training episodes that ended in each of ``N_BINS`` equal bins of joint steps."""
    rows = np.loadtxt(monitor, delimiter=",", skiprows=2, ndmin=2)
    ends = np.cumsum(rows[:, 1])
    bins = np.minimum((ends * N_BINS / budget).astype(int), N_BINS - 1)
    return [float(rows[bins == b, 0].mean()) if (bins == b).any() else None for b in range(N_BINS)]


def one_run(job: dict) -> dict:
    """
    Train and evaluate one (variant, preset, seed); returns its record (read back when it exists). The record
    holds the reloaded team's evaluation returns twice: sampling its actions (as every Spread table reports) and
    with each policy's mode (what ``tune_spread.py``'s search scored); a record without the latter gets it from
    the saved team.
    """
    th.set_num_threads(1)
    args = spread_args(job)
    record_path = os.path.join(args.out, "record.json")
    if os.path.exists(record_path):
        with open(record_path) as f:
            record = json.load(f)
    else:
        record = train_run(job, args)
    if "deterministic_returns" not in record:
        record["deterministic_returns"] = deterministic_returns(args)
        write_json(record_path, record)
    return record


def deterministic_returns(args: train_spread.Args) -> list[float]:
    """:return: the saved team's returns acting with each policy's mode, on the run's evaluation reset seeds"""
    env_kwargs = dict(N=args.n_agents, max_cycles=args.max_cycles, reward_mode=args.reward_mode,
                      continuous_actions=args.continuous)  # fmt: skip
    path = os.path.join(args.out, "models", train_spread.run_tag(args))
    make_env = lambda: spread.parallel_env(**env_kwargs)  # noqa: E731
    with DecoTeam.load(path, env=make_env, algo_class=train_spread.ALGOS[args.algo]) as team:
        return team.evaluate_episodes(args.eval_episodes, deterministic=True, seed=args.eval_seed).returns.tolist()


def spread_args(job: dict) -> train_spread.Args:
    """:return: the settings of ``train_spread.main`` for ``job``, writing into the run's own folder"""
    out = run_dir(job["out"], job["algo"], job["preset"], job["seed"], job["continuous"], job["reward_mode"])
    algo = job["algo"].removesuffix(TERMS).removesuffix(EQ5)
    searched = job["preset"] == "searched"
    args = train_spread.Args(
        algo=algo,
        preset="tuned" if searched else job["preset"],
        hyperparams=(
            os.path.join(job["hyperparams_dir"], f"{train_spread.FILE_ENTRY.get(algo, algo)}.yml") if searched else None
        ),
        estimator_form="terms" if job["algo"].endswith(TERMS) else "joint",
        timesteps=job["budget"],
        seed=job["seed"],
        continuous=job["continuous"],
        reward_mode=job["reward_mode"],
        q_advantage="critic" if job["algo"].endswith(EQ5) else job["q_advantage"],
        critic_architecture=job["critic_architecture"],
        critic_epochs=job["critic_epochs"],
        eval_episodes=job["eval_episodes"],
        out=out,
    )
    return args


def train_run(job: dict, args: train_spread.Args) -> dict:
    """
    Train, save, reload and evaluate ``job`` (:func:`train_spread.main`); returns its record, also written. Episode
    ``k`` of every evaluation (the team's, and the uniform random and, for Box actions, stand-still policies' it is
    paired with) is reset with seed ``eval_reset_seeds[k]``.
    """
    out = args.out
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
        "reward_mode": job["reward_mode"],
        "q_advantage": args.q_advantage,
        "critic_architecture": job["critic_architecture"],
        "critic_epochs": job["critic_epochs"],
        "estimator_form": args.estimator_form,
        "hyperparameters": summary["hyperparameters"],
        "eval_seed": args.eval_seed,
        "eval_reset_seeds": list(range(args.eval_seed, args.eval_seed + args.eval_episodes)),
        "code": code_version(),
        "cpu_seconds": time.process_time() - cpu,
        "wall_seconds": time.time() - wall,
        "curve": curve(os.path.join(out, f"monitor_{tag}", "team.monitor.csv"), job["budget"]),
        **{k: summary[k] for k in ("trained_mean", "random_mean", "mean_diff", "se_diff", "train_seconds")},
        "estimator_r2": float(np.mean(list(summary["estimator_r2"].values()))) if summary["estimator_r2"] else None,
        "evaluation": summary["evaluation"],
        "episode_returns": summary["episodes"]["returns"],
        "random_returns": summary["random_returns"],
        **{
            k: summary[k]
            for k in ("stand_still_mean", "stand_still_returns", "mean_diff_vs_stand_still", "se_diff_vs_stand_still")
            if k in summary
        },
    }
    write_json(os.path.join(out, "record.json"), record)
    return record


def aggregate(records: list[dict]) -> list[dict]:
    rows = []
    for preset in PRESETS:
        for algo, name in VARIANTS.items():
            runs = [r for r in records if r["algo"] == algo and r["preset"] == preset]
            if not runs:
                continue
            final = np.array([r["trained_mean"] for r in runs])
            gain = np.array([r["mean_diff"] for r in runs])
            still = [r["mean_diff_vs_stand_still"] for r in runs if "mean_diff_vs_stand_still" in r]
            ev = [r["evaluation"] for r in runs]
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
                    "gain_per_seed": gain.tolist(),
                    "gain_se_per_seed": [r["se_diff"] for r in runs],
                    "gain_vs_stand_still_per_seed": still,
                    "gain_vs_stand_still_se_per_seed": [r["se_diff_vs_stand_still"] for r in runs if still],
                    "score_mean": float(np.mean([e["score_mean"] for e in ev])),
                    "occupied_final_mean": float(np.mean([e.get("occupied_landmarks_final_mean", np.nan) for e in ev])),
                    "collisions_mean": float(np.mean([e.get("collisions_sum_mean", np.nan) for e in ev])),
                    "estimator_r2_median": float(np.median(r2)) if r2 else None,
                    "curve_mean": curve_mean.tolist(),
                    "curve_std": curve_std.tolist(),
                    "cpu_seconds": float(sum(r["cpu_seconds"] for r in runs)),
                }
            )
    return rows


def compare(records: list[dict]) -> list[dict]:
    """:data:`COMPARISONS`: per training seed, the paired mean difference over the shared evaluation seeds."""
    out = []
    by_key = {(r["algo"], r["preset"], r["seed"]): r for r in records}
    for deco, other in COMPARISONS:
        for preset in PRESETS:
            seeds = sorted(s for (a, p, s) in by_key if a == deco and p == preset and (other, p, s) in by_key)
            if not seeds:
                continue
            per_seed, se = [], []
            for seed in seeds:
                diff = np.array(by_key[(deco, preset, seed)]["episode_returns"]) - np.array(
                    by_key[(other, preset, seed)]["episode_returns"]
                )
                per_seed.append(float(diff.mean()))
                se.append(float(diff.std(ddof=1) / np.sqrt(len(diff))))
            spread = float(np.std(per_seed, ddof=1) / np.sqrt(len(per_seed))) if len(per_seed) > 1 else float("nan")
            out.append(
                {
                    "deco": VARIANTS[deco],
                    "other": VARIANTS[other],
                    "preset": preset,
                    "seeds": seeds,
                    "diff_per_seed": per_seed,
                    "se_per_seed": se,
                    "diff_mean": float(np.mean(per_seed)),
                    "se_over_seeds": spread,
                }
            )
    return out


def plot(
    rows: list[dict],
    random_mean: float,
    still_mean: float | None,
    budget: int,
    path: str,
    continuous: bool,
    reward_mode: str,
    options: str = "",
) -> None:
    """One panel per family (Q, V) that has runs; ``options`` (the advantage and critic, where not the defaults)
    goes into the titles."""
    x = (np.arange(N_BINS) + 0.5) * budget / N_BINS
    families = [f for f in ("Q", "V") if any(row["variant"].startswith(f) for row in rows)]
    fig, axes = plt.subplots(1, len(families), figsize=(6.5 * len(families), 4.8), sharey=True, squeeze=False)
    colours = {"Deco": "tab:blue", "Central": "tab:green", "Decentral": "tab:orange", "Independent": "tab:gray"}
    for ax, family in zip(axes[0], families, strict=True):
        for row in rows:
            if not row["variant"].startswith(family):
                continue
            kind = row["variant"].split("-", 1)[1].split(" ")[0].rstrip(",")
            mean, std = np.array(row["curve_mean"]), np.array(row["curve_std"])
            # Presets other than tuned or searched, and ablations (per-agent critics, terms), are dashed and unshaded.
            plain = row["preset"] in ("tuned", "searched") and " " not in row["variant"]
            label = row["variant"] + ("" if row["preset"] in ("tuned", "searched") else f" ({row['preset']})")
            label += f", {len(row['seeds'])} seeds"
            ax.plot(x, mean, color=colours[kind], ls="-" if plain else "--", lw=2, label=label)
            if plain:
                ax.fill_between(x, mean - std, mean + std, color=colours[kind], alpha=0.12)
        ax.axhline(random_mean, color="tab:red", ls=":", label=f"uniform random ({random_mean:.1f})")
        if still_mean is not None:
            ax.axhline(still_mean, color="black", ls="-.", lw=1, label=f"stand still ({still_mean:.1f})")
        setting = f"N=4, {reward_mode} rewards{', Box actions' if continuous else ''}"
        ax.set_title(f"{family}-variants on Spread ({setting})" + (f"\n{options}" if options else ""), fontsize=10)
        ax.set_xlabel("joint env steps")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="lower right")
    axes[0][0].set_ylabel("team return of training episodes (mean ± std over seeds)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--budget", type=int, default=150_000, help="joint env steps per run")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=PAPER_VARIANTS)
    parser.add_argument("--presets", nargs="+", choices=PRESETS, default=["tuned"])
    parser.add_argument("--markdown", action="store_true", help="also print the tables as Markdown")
    parser.add_argument("--setting", choices=["paper"], help="paper: --continuous --reward-mode nearest (Sec. 5.2)")
    parser.add_argument("--continuous", action="store_true", help="Box(0, 1, (5,)) actions")
    parser.add_argument("--reward-mode", choices=["private", "nearest", "shared"], default="private")
    parser.add_argument(
        "--q-advantage",
        choices=["auto", "critic", "return", "estimate"],
        default="auto",
        help="Q variants' advantage (use its own --out)",
    )
    parser.add_argument(
        "--critic-architecture",
        choices=["mlp", "decomposed", "compatible"],
        default="mlp",
        help="Q variants' critic: one MLP, or a state value plus an own-action advantage head (use its own --out)",
    )
    parser.add_argument("--critic-epochs", type=int, default=0, help="critic-only epochs per rollout (own --out)")
    parser.add_argument("--eval-episodes", type=int, default=100)
    parser.add_argument("--jobs", type=int, default=2, help="runs in parallel (one torch thread each)")
    parser.add_argument("--hyperparams-dir", default="docs/studies/data/tune_spread", help="the searched preset's")
    parser.add_argument("--record", help="also write the study JSON here, gzip-compressed (a .json.gz to keep)")
    parser.add_argument("--out", default="results/spread_paper")
    args = parser.parse_args()
    if args.setting == "paper":
        args.continuous, args.reward_mode = True, "nearest"

    # Seed by seed, so that a study stopped early has given every variant the same seeds.
    jobs = [{"algo": a, "preset": p, "seed": s} for s in args.seeds for p in args.presets for a in args.variants]
    common = {
        "budget": args.budget,
        "continuous": args.continuous,
        "reward_mode": args.reward_mode,
        "q_advantage": args.q_advantage,
        "critic_architecture": args.critic_architecture,
        "critic_epochs": args.critic_epochs,
        "eval_episodes": args.eval_episodes,
        "hyperparams_dir": args.hyperparams_dir,
    }
    jobs = [{**j, **common, "out": args.out} for j in jobs]
    start = time.time()
    with ProcessPoolExecutor(max_workers=args.jobs, mp_context=get_context("spawn")) as pool:
        records = list(pool.map(one_run, jobs))
    wall = time.time() - start

    rows = aggregate(records)
    comparisons = compare(records)
    random_mean = float(np.mean([r["random_mean"] for r in records]))
    suffix = setting_suffix(args.continuous, args.reward_mode)
    result = {
        "budget": args.budget,
        "seeds": args.seeds,
        "continuous": args.continuous,
        "reward_mode": args.reward_mode,
        "jobs": args.jobs,
        "wall_seconds_this_invocation": wall,
        "cpu_seconds_all_runs": float(sum(r["cpu_seconds"] for r in records)),
        "random_mean": random_mean,
        "variants": rows,
        "comparisons": comparisons,
        "runs": records,
    }
    write_json(os.path.join(args.out, f"spread_study{suffix}.json"), result)
    if args.record:
        write_json(args.record, result, compress=True, indent=None)
    png = os.path.join(args.out, f"spread_study{suffix}.png")
    stills = [r["stand_still_mean"] for r in records if "stand_still_mean" in r]
    plot(
        rows,
        random_mean,
        float(np.mean(stills)) if stills else None,
        args.budget,
        png,
        args.continuous,
        args.reward_mode,
        ", ".join(
            [f"q_advantage={args.q_advantage}"] * (args.q_advantage != "auto")
            + [f"{args.critic_architecture} critic"] * (args.critic_architecture != "mlp")
            + [f"{args.critic_epochs} critic-only epochs"] * (args.critic_epochs > 0)
        ),
    )

    print()
    print(
        f"Spread, N=4, {args.reward_mode} rewards, {'Box' if args.continuous else 'Discrete'} actions, "
        f"{args.budget} joint steps per run, seeds {args.seeds}; uniform random {random_mean:.2f}"
    )
    header = f"{'variant':<26}{'preset':<9}{'final return':>14}{'gain (median)':>15}{'gain (min)':>12}"
    print(header + f"{'vs still':>10}{'score':>8}{'occupied':>10}{'R²':>7}")
    for row in rows:
        r2 = "" if row["estimator_r2_median"] is None else f"{row['estimator_r2_median']:.2f}"
        still = row["gain_vs_stand_still_per_seed"]
        still_txt = f"{np.median(still):+.2f}" if still else ""
        print(
            f"{row['variant']:<26}{row['preset']:<9}"
            f"{row['final_return_median']:>8.2f} ± {row['final_return_std']:<4.2f}"
            f"{row['gain_median']:>+14.2f}{row['gain_min']:>+12.2f}{still_txt:>10}"
            f"{row['score_mean']:>8.2f}{row['occupied_final_mean']:>10.2f}{r2:>7}"
        )
    print()
    print("A minus B, paired on the same eval seeds (per training seed ± SE; mean ± SE over seeds)")
    for c in comparisons:
        seeds = ", ".join(f"{d:+.2f}±{e:.2f}" for d, e in zip(c["diff_per_seed"], c["se_per_seed"], strict=True))
        print(
            f"{c['deco']:<24} - {c['other']:<14}{c['preset']:<9}{seeds:<40}"
            f"{c['diff_mean']:+.2f} ± {c['se_over_seeds']:.2f}"
        )
    cpu_min = result["cpu_seconds_all_runs"] / 60
    print(f"CPU time of all runs {cpu_min:.1f} min; this invocation {wall / 60:.1f} min wall")
    print(f"wrote {png} and spread_study{suffix}.json")
    if args.markdown:
        print()
        print(markdown_tables(rows, comparisons, args.continuous))


def markdown_tables(rows: list[dict], comparisons: list[dict], continuous: bool) -> str:
    """:return: the study's two tables in Markdown (per variant; Deco against its counterparts)"""
    still_head = " | gain over stand-still, per seed (± SE)" if continuous else ""
    lines = [
        "| variant | preset | final return, median (± std over seeds) | gain over random, per seed (± SE)"
        + still_head
        + " | score | landmarks occupied (last step) | collisions per episode | estimator R² |",
        "|---" * (8 + bool(continuous)) + "|",
    ]
    for row in rows:
        gains = ", ".join(
            f"{g:+.2f} ± {e:.2f}" for g, e in zip(row["gain_per_seed"], row["gain_se_per_seed"], strict=True)
        )
        still = ""
        if continuous:
            pairs = zip(row["gain_vs_stand_still_per_seed"], row["gain_vs_stand_still_se_per_seed"], strict=True)
            still = " | " + ", ".join(f"{g:+.2f} ± {e:.2f}" for g, e in pairs)
        r2 = "" if row["estimator_r2_median"] is None else f"{row['estimator_r2_median']:.2f}"
        lines.append(
            f"| {row['variant']} | {row['preset']} | {row['final_return_median']:.2f} ± {row['final_return_std']:.2f}"
            f" | {gains}{still} | {row['score_mean']:.2f} | {row['occupied_final_mean']:.2f}"
            f" | {row['collisions_mean']:.2f} | {r2} |"
        )
    lines += [
        "",
        "| A − B (paired) | preset | per training seed (± SE over 100 paired episodes) | mean ± SE over seeds |",
    ]
    lines.append("|---|---|---|---|")
    for c in comparisons:
        seeds = ", ".join(f"{d:+.2f} ± {e:.2f}" for d, e in zip(c["diff_per_seed"], c["se_per_seed"], strict=True))
        lines.append(
            f"| {c['deco']} − {c['other']} | {c['preset']} | {seeds} "
            f"| {c['diff_mean']:+.2f} ± {c['se_over_seeds']:.2f} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    main()
