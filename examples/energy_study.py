"""District energy on CityLearn: every learner, both rewards, over seeds, on a held-out period, beside fixed rules.

The test bed is :mod:`sb3_deco_envs.citylearn` at its defaults: the CityLearn Challenge 2022 district of 5 buildings,
each a battery agent, the complete communication graph, 14-day training windows drawn from the first 337 days, and
the held-out period, the last 28 days (671 steps), never seen in training::

    python examples/energy_study.py --jobs 2                          # everything (docs/studies/data/energy_study)
    python examples/energy_study.py --budget 512 --seeds 0 --variants qdeco ippo --eval-days 2 --out /tmp/e  # smoke
    python examples/energy_study.py --report-only                     # the tables of the runs saved so far

Learners (:data:`VARIANTS`): Q-Deco, V-Deco, IPPO (``VIndependent(critic_input="obs")``, each critic on the agent's
own observation, de Witt et al. 2020), Q-Independent, Q-Decentral and V-Central, at the library's defaults but for
``n_envs=2`` (so that a rollout, 2 x 128 steps, fills one minibatch of the default 256). Each trains for ``--budget``
joint steps on ``reward="private"`` (each building's own bill: no externality) and on ``reward="coupled"`` (its bill
and a share of the district's charge: the team objective is the district's cost), then acts with its policies' modes
on one episode of the held-out period (deterministic: the period and the env are fixed), which records:

- *district cost*: ``sum_t C_t`` (info ``district_cost``), the team objective of the coupled reward, and its parts,
  the bills and the district charge; the team return under either reward follows from them (``-cost / 5`` coupled,
  ``-bills / 5`` private);
- CityLearn's district KPIs (``evaluate()``, ratios to the same period without control, lower is better).

A Deco (and Decentral) run also keeps its estimators' R² against the team reward on every rollout
(``team/estimator_r2``), a Central one not (it has no estimator), and after training their *own-direction* R² on
the held-out period (:func:`sb3_deco.common.team.diagnostics.own_direction_r2`: how much of the variance of the
effect of each building's own battery action on the team reward its estimate explains, by one-step
counterfactuals on copies of the env, every ``OWN_EVERY``-th hour of the policies' modes, ``OWN_DRAWS`` actions
drawn from each policy). The references, on the same period: no control,
CityLearn's ``BasicBatteryRBC`` and a hand rule (:mod:`sb3_deco_envs.citylearn_control`).

Each run writes its record (settings, seed, code version, evaluation, learning curve, R² curve, CPU time) to
``OUT/records/``; a run whose record exists is read back, so an interrupted study resumes. ``OUT/energy_study.json``
holds every record, the references and the settings (``examples/make_tables.py`` renders the docs' tables from it);
``OUT/energy_study.png`` the learning curves and the district costs. The trained teams go to ``--teams``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from study_stats import fmt, mean_se, probability_of_improvement, t_interval, verdict  # noqa: E402
from tune_spread import code_version  # noqa: E402

#: key -> (label, algorithm class name, learner options beyond the defaults)
VARIANTS: dict[str, tuple[str, str, dict[str, Any]]] = {
    "qdeco": ("Q-Deco", "QDeco", {}),
    "vdeco": ("V-Deco", "VDeco", {}),
    "ippo": ("IPPO (V-Independent, obs critic)", "VIndependent", {"critic_input": "obs"}),
    "qindependent": ("Q-Independent", "QIndependent", {}),
    "qdecentral": ("Q-Decentral", "QDecentral", {}),
    "vcentral": ("V-Central", "VCentral", {}),
}
REWARDS = ("coupled", "private")
#: The learners of the study's question, run first.
CORE = ("qdeco", "vdeco", "ippo")
#: Deco against IPPO (the question), then against its own counterparts; A - B in district cost saved by A.
COMPARISONS = [("qdeco", "ippo"), ("vdeco", "ippo"), ("qdeco", "qindependent"), ("qdeco", "qdecentral"),
               ("vdeco", "vcentral")]  # fmt: skip
KPIS = ("cost_total", "carbon_emissions_total", "ramping_average", "daily_one_minus_load_factor_average",
        "daily_peak_average", "all_time_peak_average")  # fmt: skip
SUMS = ("district_cost", "district_bill", "district_charge")
N_BUILDINGS, N_BINS = 5, 10
#: The own-direction R²'s probes: every 11th hour of the held-out period (11 is prime to 24: every hour of the day
#: is probed), 4 actions drawn per building and hour.
OWN_EVERY, OWN_DRAWS = 11, 4
#: What a record must have been run with to be read back instead of trained again.
RUN_SETTINGS = ("budget", "n_envs", "eval_split", "episode_days", "eval_days")


def days(job: dict) -> dict[str, int]:
    """:return: the env's window keywords of a job (the env's defaults in the study)"""
    return {"episode_days": job["episode_days"], "eval_days": job["eval_days"]}


def evaluate(policy: Any, reward: str, window: dict[str, int]) -> dict[str, float]:
    """:return: district cost, its parts, both team returns and the KPIs of ``policy`` on the held-out period"""
    from sb3_deco.common.team.evaluation import run_episodes
    from sb3_deco_envs.citylearn import parallel_env

    stats = run_episodes(parallel_env(reward=reward, split="eval", **window), policy, n_episodes=1, seed=0)
    out = {key: float(stats.info_sums[key][0]) for key in SUMS}
    out.update({key: float(stats.info_final[key][0]) for key in KPIS})
    out["team_return_coupled"] = -out["district_cost"] / N_BUILDINGS
    out["team_return_private"] = -out["district_bill"] / N_BUILDINGS
    out["steps"] = int(stats.lengths[0])
    return out


def curve(monitor: str, budget: int) -> list[float | None]:
    """:return: mean team return (training episodes, as trained) of the episodes ending in each of N_BINS bins"""
    with open(monitor) as f:
        lines = f.read().splitlines()[2:]  # a JSON header line, then the column names
    if not lines:
        return [None] * N_BINS
    rows = np.array([[float(x) for x in line.split(",")] for line in lines], ndmin=2)
    bins = np.minimum((np.cumsum(rows[:, 1]) * N_BINS / budget).astype(int), N_BINS - 1)
    return [float(rows[bins == b, 0].mean()) if (bins == b).any() else None for b in range(N_BINS)]


def r2_recorder() -> Any:
    """:return: a team callback that keeps ``(joint steps, team/estimator_r2)`` after every rollout's update"""
    from sb3_deco.common.team.callback import TeamCallback

    class R2Curve(TeamCallback):
        def _on_training_start(self) -> None:
            self.points: list[list[float | None]] = []

        def _on_update(self) -> bool:
            r2 = self.team.last_metrics.get("team/estimator_r2")
            if r2 is not None:
                self.points.append([int(self.team.num_timesteps), None if math.isnan(r2) else float(r2)])
            return True

    return R2Curve()


def record_path(job: dict) -> str:
    return os.path.join(job["out"], "records", f"{job['reward']}_{job['variant']}_seed{job['seed']}.json")


def job_settings(job: dict) -> dict:
    return {k: job[k] for k in RUN_SETTINGS}


def one_run(job: dict) -> dict:
    """Train, save and evaluate one (reward, variant, seed); read back where its record exists."""
    path = record_path(job)
    if os.path.exists(path):
        with open(path) as f:
            saved = json.load(f)
        if saved["settings"] != job_settings(job):
            raise ValueError(f"{path} was run with {saved['settings']}, not {job_settings(job)}: pass another --out")
        return saved
    import torch as th

    import sb3_deco
    from sb3_deco.common.team.diagnostics import own_direction_r2
    from sb3_deco_envs.citylearn import district_graph, parallel_env

    th.set_num_threads(1)  # small networks: one thread each, two runs on two cores
    label, algo_name, options = VARIANTS[job["variant"]]
    algo = getattr(sb3_deco, algo_name)
    teams = os.path.join(job["teams"], f"{job['reward']}_{job['variant']}_seed{job['seed']}")
    reward, window = job["reward"], days(job)
    cpu, wall = time.process_time(), time.time()
    team = sb3_deco.DecoTeam(
        algo, lambda: parallel_env(reward=reward, **window), district_graph(N_BUILDINGS), n_envs=job["n_envs"],
        seed=job["seed"], config={"monitor_dir": teams}, **options,
    )  # fmt: skip
    recorder = r2_recorder()
    team.learn(job["budget"], callback=[recorder])
    team.save(os.path.join(teams, "team"))
    train_cpu = time.process_time() - cpu
    evaluation = evaluate(lambda obs: team.predict(obs, deterministic=True)[0], reward, window)
    r2 = recorder.points if algo.uses_reward_estimator else None
    last = [v for _, v in (r2 or [])[-5:] if v is not None]
    run_cpu, own = time.process_time() - cpu, None
    if algo.uses_reward_estimator:
        probed = lambda: parallel_env(reward=reward, split="eval", kpis=False, **window)  # noqa: E731
        steps = 24 * window["eval_days"] - 1
        own = own_direction_r2(team, probed, steps, OWN_EVERY, OWN_DRAWS, seed=0, deterministic=True)
    record = {
        "variant": job["variant"], "label": label, "reward": reward, "seed": job["seed"], "algo": algo_name,
        "options": options, "settings": job_settings(job), "code": job["code"],
        "train_cpu_seconds": train_cpu, "cpu_seconds": run_cpu, "wall_seconds": time.time() - wall,
        "evaluation": evaluation, "curve": curve(os.path.join(teams, "team.monitor.csv"), job["budget"]),
        "estimator_r2": r2, "estimator_r2_final": float(np.mean(last)) if last else None,
        "own_direction_r2": own,
        "own_direction_cpu_seconds": time.process_time() - cpu - run_cpu,
    }  # fmt: skip
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path + ".tmp", "w") as f:
        json.dump(record, f, indent=1)
    os.replace(path + ".tmp", path)  # a killed run leaves no half-written record
    return record


def references(window: dict[str, int]) -> dict[str, dict]:
    """The fixed controllers on the held-out period (the district cost does not depend on the reward)."""
    from sb3_deco_envs.citylearn import parallel_env
    from sb3_deco_envs.citylearn_control import CityLearnRBC, SolarPeakRule, no_control

    env = parallel_env(split="eval", **window)
    rbc = CityLearnRBC(env)
    rule = SolarPeakRule(env)
    out = {
        "no control": {**evaluate(no_control, "coupled", window), "controller": "battery action 0"},
        "CityLearn RBC": {**evaluate(rbc, "coupled", window), "controller": rbc.controller_name},
        "solar-and-peak rule": {**evaluate(rule, "coupled", window), "controller": f"SolarPeakRule{rule.peak_hours}"},
    }
    return out


#: The CityLearn Challenge 2022's scoring, for the figures beside ours (no leaderboard figure is quoted: see docs).
PUBLISHED = {
    "score": "C_entry / C_no_battery + G_entry / G_no_battery (district electricity cost and CO2 emissions, each "
    "a ratio to the same period without batteries; starter kit, phase I); CityLearn 1.3.6 added a grid score, the "
    "mean of the ramping and 1 - load factor ratios at the district level",
    "data": "the 2022 challenge scored one year (8,760 h) of the 5 training buildings, 5 validation and 7 test "
    "buildings (weights 20/30/50 % in phase III); ours is 28 days of the 5 training buildings",
}


def summarise(records: list[dict], refs: dict[str, dict]) -> dict[str, Any]:
    """Per reward: each learner's means over seeds, and the paired comparisons in district cost."""
    out: dict[str, Any] = {}
    for reward in REWARDS:
        runs = {(r["variant"], r["seed"]): r for r in records if r["reward"] == reward}
        rows = []
        for key, (label, *_rest) in VARIANTS.items():
            seeds = sorted(s for v, s in runs if v == key)
            if not seeds:
                continue
            cost = [runs[key, s]["evaluation"]["district_cost"] for s in seeds]
            low, high = t_interval(cost)
            row = {"variant": key, "label": label, "seeds": seeds, "district_cost": mean_se(cost), "ci95": [low, high]}
            row.update({k: mean_se([runs[key, s]["evaluation"][k] for s in seeds]) for k in KPIS})
            r2 = [runs[key, s]["estimator_r2_final"] for s in seeds if runs[key, s]["estimator_r2_final"] is not None]
            row["estimator_r2_final"] = mean_se(r2) if r2 else None
            row["cpu_seconds_per_run"] = float(np.mean([runs[key, s]["cpu_seconds"] for s in seeds]))
            curves = np.array([[np.nan if v is None else v for v in runs[key, s]["curve"]] for s in seeds])
            row["curve_mean"] = [None if np.isnan(c).all() else float(np.nanmean(c)) for c in curves.T]
            rows.append(row)
        pairs = []
        for a, b in COMPARISONS:
            seeds = sorted(s for v, s in runs if v == a and (b, s) in runs)
            if seeds:
                ca = [runs[a, s]["evaluation"]["district_cost"] for s in seeds]
                cb = [runs[b, s]["evaluation"]["district_cost"] for s in seeds]
                saved = [y - x for x, y in zip(ca, cb, strict=True)]  # cost of B - cost of A: > 0 when A is cheaper
                pairs.append({
                    "a": a, "b": b, "seeds": seeds, "saving_per_seed": saved, "mean_se": mean_se(saved),
                    "ci95": list(t_interval(saved)), "verdict": verdict(saved),
                    "p_a_cheaper": probability_of_improvement([-c for c in ca], [-c for c in cb]),
                })  # fmt: skip
        out[reward] = {"variants": rows, "comparisons": pairs}
    out["references"] = {name: {k: ref[k] for k in ("district_cost", *KPIS)} for name, ref in refs.items()}
    return out


def plot(records: list[dict], refs: dict[str, dict], budget: int, path: str) -> None:
    fig, axes = plt.subplots(2, 2, figsize=(13, 9))
    x = (np.arange(N_BINS) + 0.5) * budget / N_BINS
    colours = plt.get_cmap("tab10")
    for col, reward in enumerate(REWARDS):
        ax = axes[0, col]
        for i, (key, (label, *_rest)) in enumerate(VARIANTS.items()):
            runs = [r for r in records if r["reward"] == reward and r["variant"] == key]
            if runs:
                c = np.array([[np.nan if v is None else v for v in r["curve"]] for r in runs])
                seen = ~np.isnan(c).all(axis=0)
                mean = np.array([np.nanmean(column) if s else np.nan for column, s in zip(c.T, seen, strict=True)])
                ax.plot(x[seen], mean[seen], marker="o", ms=3, color=colours(i), label=label)
        ax.set(title=f"{reward} reward: training episodes (14 days)", xlabel="joint env steps",
               ylabel="team return (mean over seeds)")  # fmt: skip
        if ax.lines:
            ax.legend(fontsize=7)
        ax = axes[1, col]
        labels, values, errors = [], [], []
        for key, (label, *_rest) in VARIANTS.items():
            cost = [r["evaluation"]["district_cost"] for r in records if r["reward"] == reward and r["variant"] == key]
            if cost:
                low, high = t_interval(cost) if len(cost) > 1 else (cost[0], cost[0])
                labels.append(label)
                values.append(float(np.mean(cost)))
                errors.append(0.0 if math.isnan(high) else (high - low) / 2)
        for name, ref in refs.items():
            labels.append(name)
            values.append(ref["district_cost"])
            errors.append(0.0)
        colour = ["tab:blue"] * (len(labels) - len(refs)) + ["tab:gray"] * len(refs)
        ax.barh(labels, values, xerr=errors, color=colour)
        ax.set_xlim(min(values) * 0.9, max(values) * 1.05)
        ax.set(title=f"{reward} reward: held-out district cost (95 % interval)",
               xlabel="district cost (lower is better)")  # fmt: skip
        ax.tick_params(axis="y", labelsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def print_tables(summary: dict[str, Any]) -> None:
    for reward in REWARDS:
        part = summary[reward]
        if not part["variants"]:
            continue
        print(f"\n{reward} reward: district cost on the held-out period, mean ± SE [95 % interval] over seeds")
        print(f"{'learner':<36}{'district cost':>34}{'cost KPI':>10}{'peak KPI':>10}{'R² final':>10}{'CPU s':>8}")
        for row in part["variants"]:
            r2 = row["estimator_r2_final"]
            low, high = row["ci95"]
            cost = f"{fmt(row['district_cost'][0])} ± {fmt(row['district_cost'][1])} [{fmt(low)}, {fmt(high)}]"
            print(f"{row['label']:<36}{cost:>34}{row['cost_total'][0]:>10.3f}{row['daily_peak_average'][0]:>10.3f}"
                  f"{'' if r2 is None else f'{r2[0]:.3f}':>10}{row['cpu_seconds_per_run']:>8.0f}")  # fmt: skip
        for name, ref in summary["references"].items():
            cells = f"{fmt(ref['district_cost']):>34}{ref['cost_total']:>10.3f}{ref['daily_peak_average']:>10.3f}"
            print(f"{name:<36}{cells}")
        for c in part["comparisons"]:
            low, high = c["ci95"]
            print(f"  {VARIANTS[c['a']][0]} vs {VARIANTS[c['b']][0]}: saves {fmt(c['mean_se'][0], signed=True)} "
                  f"[{fmt(low, signed=True)}, {fmt(high, signed=True)}] ({c['verdict']}), "
                  f"P(A cheaper) {c['p_a_cheaper']:.2f}")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--budget", type=int, default=8192, help="joint env steps per run")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--rewards", nargs="+", choices=REWARDS, default=list(REWARDS))
    parser.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=list(VARIANTS))
    parser.add_argument("--n-envs", type=int, default=2, help="env copies (a rollout of 128 steps each)")
    parser.add_argument("--episode-days", type=int, default=14, help="days per training window (the env's default)")
    parser.add_argument("--eval-days", type=int, default=28, help="days of the held-out period (the env's default)")
    parser.add_argument("--jobs", type=int, default=1, help="runs at once, one process and one torch thread each")
    parser.add_argument("--out", default=os.path.join("docs", "studies", "data", "energy_study"))
    parser.add_argument("--teams", default=os.path.join("results", "energy_study"), help="where the teams are saved")
    parser.add_argument("--report-only", action="store_true", help="train nothing: report the runs already saved")
    args = parser.parse_args()
    if args.budget < 1 or args.n_envs < 1 or args.jobs < 1:
        parser.error("--budget, --n-envs and --jobs must be >= 1")
    os.makedirs(args.out, exist_ok=True)
    common = {"budget": args.budget, "n_envs": args.n_envs, "eval_split": "eval", "episode_days": args.episode_days,
              "eval_days": args.eval_days, "out": args.out,
              "teams": args.teams, "code": code_version()}  # fmt: skip
    # The question's runs first (Deco and IPPO), seed by seed, so that a study stopped early has complete pairs.
    tiers = [[v for v in args.variants if v in CORE], [v for v in args.variants if v not in CORE]]
    jobs = [{**common, "reward": r, "variant": v, "seed": s} for tier in tiers for r in args.rewards
            for s in args.seeds for v in tier]  # fmt: skip
    if args.report_only:
        jobs = [j for j in jobs if os.path.exists(record_path(j))]
    start = time.time()
    if args.jobs > 1:
        with ProcessPoolExecutor(max_workers=args.jobs, mp_context=get_context("spawn")) as pool:
            records = list(pool.map(one_run, jobs))
    else:
        records = [one_run(j) for j in jobs]
    cpu = time.process_time()
    refs = references(days(common))
    refs_cpu = time.process_time() - cpu
    summary = summarise(records, refs)
    result = {
        "settings": {k: v for k, v in common.items() if k not in ("out", "teams")}, "seeds": args.seeds,
        "cpu_seconds_all_runs": float(sum(r["cpu_seconds"] for r in records)), "cpu_seconds_references": refs_cpu,
        "wall_seconds_this_invocation": time.time() - start, "summary": summary, "references": refs,
        "published": PUBLISHED, "runs": records,
    }  # fmt: skip
    with open(os.path.join(args.out, "energy_study.json"), "w") as f:
        json.dump(result, f, indent=1)
    plot(records, refs, args.budget, os.path.join(args.out, "energy_study.png"))
    print_tables(summary)
    total = (result["cpu_seconds_all_runs"] + refs_cpu) / 60
    print(f"\nCPU time of all runs and references {total:.1f} min; wrote {args.out}/energy_study.json and .png")


if __name__ == "__main__":
    main()
