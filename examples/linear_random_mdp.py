"""The paper's Sec. 5.1 experiment (Fig. 1-4): the random networked MDP with linear function approximation.

N=10 agents, |S|=10, binary actions; Boltzmann policies linear in f(s, a^i) (L=6), linear reward estimators on
φ(s, a) (K=12), linear critics on ϕ(s) (D=5): Q̃ on ϕ(s) ⊗ onehot(a^i), joint Q on φ(s, a), V on ϕ(s). C_t is
drawn i.i.d. each iteration (each edge of a random connected graph drops with probability 0.3, Metropolis
weights on the rest, so C_t stays doubly stochastic). Online: one env step per iteration, α_t = cα/t^0.85 for the
critic, μ and λ, β_t = cβ/t^0.95 for the actor, through the algorithm classes' batched linear path
(:class:`sb3_deco.contrib.linear.batched_team.BatchedLinearTeam`, tested equal to the per-agent SB3 path)::

    python examples/linear_random_mdp.py --setting paper --seeds 0 1 2 3 4 --out results/linear_paper \
        --record docs/studies/data/linear_paper.json.gz
    python examples/linear_random_mdp.py --setting tuned --seeds 0 1 2 3 4 --out results/linear_tuned \
        --record docs/studies/data/linear_tuned.json.gz
    python examples/linear_random_mdp.py --sweep --seeds 0 1 2 3 4 --out results/linear_sweep
    python examples/linear_random_mdp.py --feature-study --seeds 0 1 2 3 4 --out results/linear_features

Seed k is both the MDP instance and the run's seed. Each run records the exact J(π_t) of its current policies,
and the report compares it with J(uniform), J* (best centralised policy) and the ceiling of the linear policy
class (exact gradient ascent on J(θ)). ``DIR/results.json`` holds one record per variant and seed: ``variant``,
``seed``, the final exact ``J``, ``J_star``, ``J_uniform``, ``J_ceiling`` and the final per-agent action
probabilities ``policies[i][s][a]``, with the curves, the value errors after 3000 steps and the run's CPU seconds;
the study's settings, seeds and code version (git commit) beside them. ``--record`` writes the same JSON
gzip-compressed, for ``docs/studies/data`` (``examples/linear_tables.py`` renders the docs' table from it).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

import numpy as np
from linear_mdp_report import (
    ablation_table,
    plot_ablation,
    plot_curves,
    plot_values,
    print_ablation,
    print_table,
    save_ablation,
    summarise,
)
from linear_mdp_runs import (
    ABLATION_CONFIGS,
    ABLATION_ITERATIONS,
    ABLATION_ONLY,
    PAPER_VARIANTS,
    RECOMMENDED,
    SETTINGS,
    SWEEP_GRID,
    SWEEP_VARIANTS,
    VARIANTS,
    Run,
    effective_options,
    one_run,
    references,
    run_all,
    uses_estimator,
    variant_family,
)
from study_records import write_json
from tune_spread import code_version


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--setting", choices=list(SETTINGS), default="paper")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--out", default="results/linear")
    parser.add_argument("--iterations", type=int, help="override the setting's horizon")
    parser.add_argument("--alpha-scale", type=float, help="cα of α_t = cα / t^0.85 (critic, μ, λ)")
    parser.add_argument("--beta-scale", type=float, help="cβ of β_t = cβ / t^0.95 (actor)")
    parser.add_argument("--beta-offset", type=float, default=0.0, help="t_0 of β_t = cβ / (t + t_0)^0.95")
    parser.add_argument("--reward-features", type=int, help="K of the estimator's φ(s, a); 0 for tabular")
    parser.add_argument(
        "--variants", nargs="+", choices=list(VARIANTS), help="default: the paper's six (all 8 for realisable)"
    )
    parser.add_argument("--sweep", action="store_true", help="the step-size sweep that chose the tuned setting")
    parser.add_argument("--feature-study", action="store_true", help="Deco/Central for K in 12, 48, 192 and tabular")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--record-every", type=int, default=100, help="iterations between two exact J records")
    parser.add_argument("--plot-only", action="store_true", help="redraw the figures from DIR/results.json")
    parser.add_argument("--record", help="also write DIR/results.json here, gzip-compressed (a .json.gz to keep)")
    parser.add_argument("--realisable", action="store_true", help="the instance whose r̄ is linear in φ")
    parser.add_argument("--mu-source", choices=["reward", "estimate"], default="reward", help="μ on r^i or on r̂")
    parser.add_argument("--actor-warmup", type=int, default=0, help="iterations before the actor moves")
    parser.add_argument("--estimator-step", choices=["sgd", "nlms"], default="sgd", help="LMS or normalised LMS")
    parser.add_argument(
        "--own-features", choices=["policy", "tabular"], default="policy", help="the features of V-Deco's ζ"
    )
    parser.add_argument(
        "--ablation",
        action="store_true",
        help="the grid of options beyond the paper's listing (6k iterations, the tuned scales)",
    )
    args = parser.parse_args()
    if args.setting == "realisable":
        # The realisable instance with the recommended options (unless some are given), every variant.
        args.realisable = True
        recommended = ABLATION_CONFIGS[RECOMMENDED]
        if (args.mu_source, args.estimator_step, args.actor_warmup) == ("reward", "sgd", 0):
            args.mu_source, args.estimator_step = recommended["mu_source"], recommended["estimator_step"]
        args.variants = args.variants or list(VARIANTS)
    args.variants = args.variants or PAPER_VARIANTS
    os.makedirs(args.out, exist_ok=True)
    setting = dict(SETTINGS[args.setting])
    for key in ("iterations", "alpha_scale", "beta_scale"):
        if getattr(args, key) is not None:
            setting[key] = getattr(args, key)
    start = time.time()
    if args.sweep:
        sweep(args, setting)
    elif args.feature_study:
        feature_study(args, setting)
    elif args.ablation:
        ablation(args)
    else:
        study(args, setting)
    print(f"wall time {time.time() - start:.0f} s")


def study(args: argparse.Namespace, setting: dict) -> None:
    label = (
        f"{args.setting}: {setting['iterations']} iterations, "
        f"cα={setting['alpha_scale']:g}, cβ={setting['beta_scale']:g}"
        + (f", β offset {args.beta_offset:g}" if args.beta_offset else "")
        + (", realisable r̄" if args.realisable else "")
        + (f", μ on {args.mu_source}" if args.mu_source != "reward" else "")
        + (f", actor warm-up {args.actor_warmup}" if args.actor_warmup else "")
        + (", NLMS" if args.estimator_step != "sgd" else "")
        + (f", ζ on {args.own_features} features" if args.own_features != "policy" else "")
    )
    if args.plot_only:
        with open(os.path.join(args.out, "results.json")) as f:
            saved = json.load(f)
        refs = {int(k): v for k, v in saved["references"].items()}
        records, rows = saved["runs"], saved["summary"]
    else:
        refs = references(args.seeds, 10, 10, args.jobs, args.realisable)
        runs = [
            Run(
                name,
                seed,
                reward_features=args.reward_features,
                record_every=args.record_every,
                beta_offset=args.beta_offset,
                realisable=args.realisable,
                # An option a variant has no use for is left off (μ on r̂ without an estimator is refused).
                mu_source=args.mu_source if VARIANTS[name].reward_source == "estimate" else "reward",
                actor_warmup_steps=args.actor_warmup,
                estimator_step=args.estimator_step if uses_estimator(name) else "sgd",
                own_features=args.own_features,
                **setting,
            )
            for name in args.variants
            for seed in args.seeds
        ]
        records = run_all(runs, args.jobs)
        rows = summarise(records, refs)
        saved = {
            "setting": args.setting,
            **setting,
            "seeds": args.seeds,
            "variants": args.variants,
            "argv": sys.argv[1:],
            "code": code_version(),
            "jobs": args.jobs,
            "cpu_seconds_all_runs": float(sum(r["cpu_seconds"] for r in records)),
            "references": refs,
            "summary": rows,
            "runs": records,
        }
        write_json(os.path.join(args.out, "results.json"), saved, indent=None)
    if args.record:
        write_json(args.record, saved, compress=True, indent=None)
    print_table(rows, refs, label)
    families = {r["variant"][0] for r in records}  # "Q-..." or "V-..."; plot only the families that ran
    for family, fig in (("Q", "fig1_q_returns"), ("V", "fig2_v_returns")):
        if family in families:
            plot_curves(records, refs, family, os.path.join(args.out, f"{fig}.png"), f"{family}-variants, {label}")
    for family, fig in (("Q", "fig3_q_values"), ("V", "fig4_v_values")):
        if family in families:
            plot_values(records, family, os.path.join(args.out, f"{fig}.png"), f"{family}-values, {label}")
    figures = "fig1-fig4" if families == {"Q", "V"} else ("fig1, fig3" if "Q" in families else "fig2, fig4")
    print(f"wrote {'' if args.plot_only else 'results.json and '}{figures} PNGs to {args.out}")


def sweep(args: argparse.Namespace, setting: dict) -> None:
    """The grid of step-size scales, scored by the Central variants' median share of the gap closed."""
    refs = references(args.seeds, 10, 10, args.jobs)
    names = list(SWEEP_VARIANTS)
    runs = [
        Run(name, seed, setting["iterations"], ca, cb, record_every=setting["iterations"])
        for ca, cb in SWEEP_GRID
        for name in names
        for seed in args.seeds
    ]
    records = run_all(runs, args.jobs)
    summarise(records, refs)
    table = []
    print(f"\nstep-size sweep, {setting['iterations']} iterations, seeds {args.seeds}: median share of the gap closed")
    print(f"{'cα':>6}{'cβ':>8}" + "".join(f"{n:>12}" for n in names))
    for ca, cb in SWEEP_GRID:
        cells = {}
        for n in names:
            mine = [r for r in records if (r["alpha_scale"], r["beta_scale"], r["variant"]) == (ca, cb, n)]
            cells[n] = float(np.median([r["gap_closed"] for r in mine]))
        table.append({"alpha_scale": ca, "beta_scale": cb, **cells})
        print(f"{ca:>6g}{cb:>8g}" + "".join(f"{cells[n]:>12.3f}" for n in names))
    with open(os.path.join(args.out, "sweep.json"), "w") as f:
        json.dump(
            {
                "iterations": setting["iterations"],
                "seeds": args.seeds,
                "references": refs,
                "table": table,
                "runs": [{k: v for k, v in r.items() if k != "policies"} for r in records],
            },
            f,
        )


def feature_study(args: argparse.Namespace, setting: dict) -> None:
    """Deco's gain over its Central counterpart's for estimator feature sizes K, and tabular φ on a small N."""
    configs = [(10, 12), (10, 48), (10, 192), (4, 12), (4, 48), (4, 0)]
    out = []
    for n_agents in sorted({n for n, _ in configs}, reverse=True):
        refs = references(args.seeds, n_agents, 10, args.jobs)
        runs = [
            Run(name, seed, n_agents=n_agents, record_every=setting["iterations"], **setting)
            for name in ("Q-Central", "V-Central")
            for seed in args.seeds
        ]
        runs += [
            Run(name, seed, n_agents=n_agents, reward_features=k, record_every=setting["iterations"], **setting)
            for nn, k in configs
            if nn == n_agents
            for name in ("Q-Deco", "V-Deco")
            for seed in args.seeds
        ]
        records = run_all(runs, args.jobs)
        for nn, k in configs:
            if nn != n_agents:
                continue
            mine = [r for r in records if "Central" in r["variant"] or r["reward_features"] == k]
            rows = summarise(mine, refs)
            for row in rows:
                if variant_family(row["variant"]) == "Deco":
                    central = next(c for c in rows if c["variant"] == row["variant"][0] + "-Central")
                    out.append(
                        {
                            "n_agents": n_agents,
                            "K": "tabular" if k == 0 else k,
                            **row,
                            "central_gap_closed_median": central["gap_closed_median"],
                        }
                    )
    print(f"\nestimator features: Deco gain / Central gain, {setting['iterations']} iterations, seeds {args.seeds}")
    print(f"{'N':>3}{'K':>9}{'variant':>9}{'Deco/Central':>14}{'gap closed':>12}{'(Central)':>11}{'estimator R²':>14}")
    for row in out:
        print(
            f"{row['n_agents']:>3}{row['K']!s:>9}{row['variant']:>9}{row['deco_over_central_median']:>14.3f}"
            f"{row['gap_closed_median']:>12.3f}{row['central_gap_closed_median']:>11.3f}"
            f"{row['estimator_r2_median']:>14.3f}"
        )
    with open(os.path.join(args.out, "features.json"), "w") as f:
        json.dump({"setting": setting, "seeds": args.seeds, "table": out}, f, indent=2)


def ablation(args: argparse.Namespace) -> None:
    """
    The grid of options on one instance: every variant under the paper's listing, each option alone, the
    recommended pair and all together (each run once per seed and distinct set of options), at the tuned
    scales and :data:`ABLATION_ITERATIONS` iterations. Per config: the median gap closed per variant, and the gain
    ratio Deco/Central against Central under the same config (the options that apply to it).
    """
    iterations = args.iterations or ABLATION_ITERATIONS
    # The tuned scales (at the paper's, no variant moves from J(uniform) in 10k iterations), unless given.
    alpha = args.alpha_scale or SETTINGS["tuned"]["alpha_scale"]
    beta = args.beta_scale or SETTINGS["tuned"]["beta_scale"]
    instance = "realisable" if args.realisable else "paper"
    refs = references(args.seeds, 10, 10, args.jobs, args.realisable)
    wanted: dict[tuple, Run] = {}
    for config_name, config in ABLATION_CONFIGS.items():
        for name in VARIANTS:
            opts = effective_options(name, config)
            if (config and not opts) or config_name not in ABLATION_ONLY.get(name, ABLATION_CONFIGS):
                continue  # nothing in this config changes the variant: its paper run stands for it
            for seed in args.seeds:
                key = (name, seed, tuple(sorted(opts.items())))
                wanted[key] = Run(
                    name,
                    seed,
                    iterations,
                    alpha,
                    beta,
                    realisable=args.realisable,
                    record_every=args.record_every,
                    **opts,
                )
    path = os.path.join(args.out, "ablation.json")
    done: dict[tuple, dict] = {}
    if os.path.exists(path):  # resumable: reuse the runs of an earlier, interrupted call
        with open(path) as f:
            for r in json.load(f)["runs"]:
                if (r["iterations"], r["alpha_scale"], r["beta_scale"]) != (iterations, alpha, beta):
                    raise ValueError(f"{path} holds runs of other iterations or scales: use another --out")
                done[(r["variant"], r["seed"], tuple(sorted(r["options"].items())))] = r
    todo = [run for key, run in wanted.items() if key not in done]
    print(f"ablation, {instance} instance, cα={alpha:g}, cβ={beta:g}, {iterations} iterations: {len(wanted)} runs")
    print(f"{len(wanted) - len(todo)} of them done in an earlier call")
    with ProcessPoolExecutor(max_workers=args.jobs, mp_context=get_context("spawn")) as pool:
        for record in pool.map(one_run, todo):
            done[(record["variant"], record["seed"], tuple(sorted(record["options"].items())))] = record
            save_ablation(path, instance, iterations, refs, list(done.values()))
    records = [done[key] for key in wanted]
    table = ablation_table(records, refs)
    save_ablation(path, instance, iterations, refs, records, table)
    print_ablation(table, instance, iterations, args.seeds)
    plot_ablation(records, refs, table, os.path.join(args.out, "ablation.png"), instance)
    print(f"wrote ablation.json and ablation.png to {args.out}")


if __name__ == "__main__":
    main()
