"""Traffic-signal control on RESCO's networks (sumo-rl): Deco against its counterparts and two references.

Every learner trains on sumo-rl's defaults (``sb3_deco_envs.sumo``: 16 signals on ``grid4x4``, 5 s per step, each
signal's reward the change in its incoming vehicles' accumulated waiting time) with the library's default
hyperparameters, on the road network's signal graph (``sb3_deco_envs.sumo_graph``). The learners are
Q-/V-Deco, their Decentral, Central and Independent counterparts, independent learners on spatially discounted
neighbourhood rewards ``r^i + α Σ_{j∈N(i)} r^j`` (``sb3_deco_envs.neighbourhood_reward``; Chu et al., ICLR 2020, α =
0.9 as their traffic-grid configuration ``config_ia2c_cu_grid.ini``), and Deco with κ-hop estimators
(``estimator_kappa``), and Q-Deco and V-Deco on the true team reward in place of their estimate (``qdeco_oracle``,
``vdeco_oracle``, from ``oracle_learners``: they read every signal's reward). The references are SUMO running the
network's own fixed programme and max pressure (``sb3_deco_envs.sumo_control``)::

    python examples/traffic_study.py --net grid4x4 --budget 72000 --seeds 0 1 2 --jobs 2 --out results/traffic
    python examples/traffic_study.py --num-seconds 300 --budget 240 --seeds 0 --eval-episodes 1 --out /tmp/t
    python examples/traffic_study.py --reward-fn queue --out results/traffic_queue    # another of sumo-rl's rewards

Each trained team is evaluated (deterministic actions) on the same ``--eval-episodes`` SUMO seeds as the
references, on SUMO's own trip statistics: average trip time and delay (``timeLoss + departDelay``, with
vehicles still waiting to depart), as RESCO reports them, and waiting time, beside the team return ``Σ_t r̄_t``
(which, for ``diff-waiting-time`` rewards, telescopes to minus the accumulated waiting time at the end / 100).
Learners are reported as mean ± SE over training seeds (each seed's mean over the evaluation episodes), the
references as mean ± SE over the evaluation episodes; Deco is compared paired with its counterparts on the same
seeds. Beside the deterministic evaluation the learners' last 10 training episodes (stochastic policies) are
reported too: that is RESCO's "final" figure, and a greedy signal policy can hold phases that its stochastic
policy would switch. A run whose ``record.json`` exists is read back, not rerun, and so is one found in a study
JSON passed to ``--include`` (``docs/studies/data/`` keeps the runs the documentation reports). Writes
``traffic_<net>.json`` and ``.png``.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import time
import warnings
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import oracle_learners  # noqa: E402
from matplotlib.ticker import ScalarFormatter  # noqa: E402
from pettingzoo.utils.wrappers import BaseParallelWrapper  # noqa: E402
from study_records import included_runs, write_json  # noqa: E402
from tune_spread import code_version  # noqa: E402

#: name -> (label, algorithm class name in sb3_deco or oracle_learners, options): "nbr" trains on neighbourhood rewards,
#: "kappa" uses κ-hop estimators, "terms" the reward estimate as a sum of per-agent terms (``form="terms"``),
#: "qest" the step's own effect from the reward estimate and the critic for what follows (``q_advantage="estimate"``),
#: "obs" the critic on the signal's own observation in place of the global state (``critic_input="obs"``);
#: an oracle (``oracle_learners``) learns from the true team reward in place of the estimate
VARIANTS: dict[str, tuple[str, str, dict[str, bool]]] = {
    "qdeco": ("Q-Deco", "QDeco", {}),
    "qdeco_kappa": ("Q-Deco, κ-hop estimator", "QDeco", {"kappa": True}),
    "qdeco_terms": ("Q-Deco, per-agent terms", "QDeco", {"terms": True}),
    "qdeco_terms_qest": ("Q-Deco, per-agent terms, the step from the estimate", "QDeco", {"terms": True, "qest": True}),
    "qdeco_terms_obs": (
        "Q-Deco, per-agent terms, critic on the own observation",
        "QDeco",
        {"terms": True, "obs": True},
    ),
    "qdeco_obs": ("Q-Deco, critic on the own observation", "QDeco", {"obs": True}),
    "qdeco_oracle": ("Q-Deco on the true r̄ (oracle)", "QDecoOnTeamReward", {}),
    "qdecentral": ("Q-Decentral", "QDecentral", {}),
    "qcentral": ("Q-Central", "QCentral", {}),
    "qindependent": ("Q-Independent", "QIndependent", {}),
    "qindependent_nbr": ("Q-Independent, neighbourhood reward", "QIndependent", {"nbr": True}),
    "vdeco": ("V-Deco", "VDeco", {}),
    "vdeco_kappa": ("V-Deco, κ-hop estimator", "VDeco", {"kappa": True}),
    "vdeco_terms": ("V-Deco, per-agent terms", "VDeco", {"terms": True}),
    "vdeco_oracle": ("V-Deco on the true r̄ (oracle)", "VDecoOnTeamReward", {}),
    "vdecentral": ("V-Decentral", "VDecentral", {}),
    "vcentral": ("V-Central", "VCentral", {}),
    "vindependent": ("V-Independent (IPPO)", "VIndependent", {}),
    "vindependent_nbr": ("V-Independent, neighbourhood reward", "VIndependent", {"nbr": True}),
}
REFERENCES = {"fixed_time": "Fixed time (network's programme)", "max_pressure": "Max pressure"}
COMPARISONS = [
    (f"{family}deco", other)
    for family in ("q", "v")
    for other in (f"{family}decentral", f"{family}central", f"{family}independent", f"{family}independent_nbr")
] + [(f"{f}deco_{kind}", f"{f}deco") for kind in ("kappa", "terms") for f in ("q", "v")]
COMPARISONS += [
    (f"qdeco_terms_{kind}", other) for kind in ("qest", "obs") for other in ("qdeco_terms", "qdeco", "vindependent")
]
COMPARISONS += [("qdeco_obs", "qdeco"), ("qdeco_obs", "vindependent"), ("qdeco_terms_obs", "qdeco_obs")]
COMPARISONS += oracle_learners.COMPARISONS
METRICS = ("delay", "trip_time", "waiting_time", "return")
#: sumo-rl's rewards of one signal; the first is its default (the change in accumulated waiting time).
REWARD_FNS = ("diff-waiting-time", "queue", "pressure", "average-speed")
DEFAULT_REWARD = REWARD_FNS[0]
EVAL_SEED, N_BINS = 10_000, 20
#: Training episodes at the end of a run that RESCO's "final" figure averages.
FINAL_EPISODES = 10

#: RESCO's published results (Ault & Sharon, NeurIPS 2021 Datasets and Benchmarks; github.com/Pi-Star-Lab/RESCO at
#: commit fc65e91): the per-episode averages in ``resco_benchmark/utils/avg_timeLoss.py`` (delay: timeLoss +
#: departDelay, with never-departed vehicles) and ``avg_duration.py`` (trip time), plotted in the README's
#: ``delays.png``. Learners: the mean of the last 10 training episodes ("final"; IDQN and MPLight trained 100
#: episodes, IPPO and FMA2C 1,400) and the best episode (the figure's markers for IPPO and FMA2C). References:
#: the mean of their 30 episodes. RESCO lists no fixed-time result for these two networks (empty lists). The
#: data file's MAXPRESSURE and MAXWAVE (greedy) rows appear swapped in delays.png (its "Max Pressure" line is at
#: the file's MAXWAVE values). RESCO's settings differ from sumo-rl's: 10 s steps and 3 s yellow on grid4x4 (5 s
#: and 2 s on arterial4x4; sumo-rl: 5 s, 2 s yellow, 5 s minimum green), a new demand file each episode, its own
#: states and rewards, SUMO 1.9; our own references anchor the comparison.
RESCO_PUBLISHED: dict[str, dict[str, dict[str, float | None]]] = {
    "grid4x4": {
        "MAXPRESSURE": {"delay": 52.55, "trip_time": None},
        "MAXWAVE (greedy)": {"delay": 34.32, "trip_time": None},
        "IDQN": {"delay": 34.07, "delay_best": 32.95, "trip_time": 145.55, "trip_time_best": 144.09},
        "IPPO": {"delay": 45.90, "delay_best": 44.00, "trip_time": 157.34, "trip_time_best": 153.96},
        "MPLight": {"delay": 47.94, "delay_best": 46.91, "trip_time": 159.35, "trip_time_best": 157.77},
        "FMA2C": {"delay": 106.46, "delay_best": 99.77, "trip_time": 217.28, "trip_time_best": 209.28},
    },
    "arterial4x4": {
        "MAXPRESSURE": {"delay": 952.75, "trip_time": None},
        "MAXWAVE (greedy)": {"delay": 820.81, "trip_time": None},
        "IDQN": {"delay": 1316.15, "delay_best": 1168.32, "trip_time": 927.20, "trip_time_best": 689.77},
        "IPPO": {"delay": 1457.62, "delay_best": 686.62, "trip_time": 970.07, "trip_time_best": 505.40},
        "MPLight": {"delay": 989.60, "delay_best": 837.75, "trip_time": 439.99, "trip_time_best": 379.60},
        "FMA2C": {"delay": 773.32, "delay_best": 654.13, "trip_time": 367.96, "trip_time_best": 326.22},
    },
}


class TripLog(BaseParallelWrapper):
    """Appends each training episode's trip statistics and team return (of private rewards) to a JSON-lines file."""

    def __init__(self, env: Any, path: str):
        super().__init__(env)
        self.path, self.team_return = path, 0.0

    def reset(self, seed: int | None = None, options: dict | None = None) -> Any:
        self.team_return = 0.0
        return self.env.reset(seed=seed, options=options)

    def step(self, actions: dict) -> Any:
        obs, rewards, terms, truncs, infos = self.env.step(actions)
        agents = list(rewards)
        self.team_return += float(np.mean([infos[a].get("private_reward", rewards[a]) for a in agents]))
        if agents and all(terms[a] or truncs[a] for a in agents):
            from sb3_deco_envs.sumo import TRIP_KEYS

            row = {k: infos[agents[0]][k] for k in TRIP_KEYS if k in infos[agents[0]]}
            with open(self.path, "a") as f:
                f.write(json.dumps({**row, "return": self.team_return}) + "\n")
        return obs, rewards, terms, truncs, infos


def make_env(
    net: str, num_seconds: int, alpha: float | None = None, log: str | None = None, reward_fn: str = DEFAULT_REWARD
) -> Any:
    """The study's env: RESCO network ``net`` on sumo-rl's ``reward_fn``, optionally on neighbourhood rewards and
    logging its episodes."""
    from sb3_deco_envs import sumo
    from sb3_deco_envs.neighbourhood_reward import NeighbourhoodReward
    from sb3_deco_envs.sumo_graph import env_graph

    env: Any = sumo.resco_env(net, num_seconds=num_seconds, sumo_warnings=False, reward_fn=reward_fn)
    if alpha is not None:
        env = NeighbourhoodReward(env, env_graph(env), alpha)
    return TripLog(env, log) if log else env


def evaluate(env: Any, act: Any, episodes: int) -> dict[str, list[float]]:
    from sb3_deco_envs.sumo_control import evaluate_trips

    stats = evaluate_trips(env, act, episodes, seed=EVAL_SEED)
    env.close()
    return {"return": stats.returns.tolist(), **{k: stats.info_final[k].tolist() for k in METRICS if k != "return"}}


#: What a run's record must have been run with to be read back instead of rerun (references: the first three).
RUN_SETTINGS = (
    "net", "num_seconds", "eval_episodes", "reward_fn", "budget", "n_envs", "n_steps", "alpha", "kappa", "normalize"
)  # fmt: skip


def job_settings(job: dict) -> dict:
    """:return: the settings that a record of ``job`` must have been run with"""
    return {k: job[k] for k in (RUN_SETTINGS if job["name"] in VARIANTS else RUN_SETTINGS[:4])}


def check_settings(saved: dict, settings: dict, where: str) -> None:
    """Refuses a record run with other settings than ``settings``."""
    # Records from before the reward and normalisation were settings ran on the default reward, unnormalised.
    defaults = {k: v for k, v in {"reward_fn": DEFAULT_REWARD, "normalize": False}.items() if k in settings}
    if {**defaults, **saved.get("settings", {})} != settings:
        raise ValueError(
            f"{saved['name']}, seed {saved['seed']}, was run with {saved.get('settings')}, not {settings}: {where}"
        )


def one_run(job: dict) -> dict:
    """Train and evaluate one (variant, seed), or evaluate one reference; returns its record."""
    out = os.path.join(job["out"], "runs", f"{job['net']}_{job['name']}_seed{job['seed']}")
    record_path = os.path.join(out, "record.json")
    settings = job_settings(job)
    if os.path.exists(record_path):
        with open(record_path) as f:
            saved = json.load(f)
        check_settings(saved, settings, f"{record_path}: pass another --out, or remove it")
        return saved
    os.makedirs(out, exist_ok=True)
    import sb3_deco
    from sb3_deco_envs import sumo, sumo_control
    from sb3_deco_envs.sumo_graph import signal_graph

    net, seconds, reward_fn = job["net"], job["num_seconds"], job["reward_fn"]
    cpu, wall = time.process_time(), time.time()
    record: dict[str, Any] = {
        "name": job["name"], "seed": job["seed"], "net": net, "num_seconds": seconds, "settings": settings
    }  # fmt: skip
    if job["name"] in REFERENCES:
        if job["name"] == "fixed_time":
            env = sumo_control.fixed_time_env(net, num_seconds=seconds, sumo_warnings=False, reward_fn=reward_fn)
            act: Any = sumo_control.FixedTimePolicy(env)
        else:
            env = sumo.resco_env(net, num_seconds=seconds, sumo_warnings=False, reward_fn=reward_fn)
            act = sumo_control.MaxPressurePolicy(env)
        record["evaluation"] = evaluate(env, act, job["eval_episodes"])
    else:
        _, algo, options = VARIANTS[job["name"]]
        spec = sumo.RESCO_NETWORKS[net]
        graph = signal_graph(os.path.join(sumo.NETS, "RESCO", spec["net"]))
        log = os.path.join(out, "train_trips.jsonl")
        if os.path.exists(log):
            os.remove(log)  # a run interrupted before its record restarts from scratch
        alpha = job["alpha"] if options.get("nbr") else None
        factory = functools.partial(make_env, net, seconds, alpha, log, reward_fn)
        copies = sumo.copies_kwargs(job["n_envs"])
        kappa = job["kappa"] if options.get("kappa") else None
        extra: dict[str, Any] = {"estimator": {"form": "terms"}} if options.get("terms") else {}  # form's defaults
        if options.get("qest"):
            extra["q_advantage"] = "estimate"
        if options.get("obs"):
            extra["critic_input"] = "obs"
        learner = oracle_learners.learner_class(algo)
        team = sb3_deco.DecoTeam(
            learner, factory, graph, n_envs=copies["n_envs"], seed=job["seed"],
            config={"env_workers": copies["env_workers"], "estimator_kappa": kappa},
            n_steps=job["n_steps"], normalize=job["normalize"], **extra,
        )  # fmt: skip
        start = time.time()
        team.learn(job["budget"])
        record["train_seconds"] = time.time() - start
        record["train_steps_per_second"] = job["budget"] / record["train_seconds"]
        team.close()  # libsumo: one simulation per process, so the training copies go before evaluation
        if job["save_teams"]:
            team.save(os.path.join(out, "team"))
        act = lambda obs: team.predict(obs, deterministic=True)[0]  # noqa: E731
        record["evaluation"] = evaluate(
            sumo.resco_env(net, num_seconds=seconds, sumo_warnings=False, reward_fn=reward_fn),
            act,
            job["eval_episodes"],
        )
        record["training"] = []  # no training episode may have ended at a tiny budget
        if os.path.exists(log):
            with open(log) as f:
                record["training"] = [json.loads(line) for line in f]
        record.update({k: job[k] for k in ("budget", "n_envs", "n_steps")})
        record["alpha"] = job["alpha"] if options.get("nbr") else None
        record["kappa"] = job["kappa"] if options.get("kappa") else None
    record["cpu_seconds"] = time.process_time() - cpu
    record["wall_seconds"] = time.time() - wall
    write_json(record_path, record)
    return record


def mean_se(values: list[float]) -> tuple[float, float]:
    x = np.asarray(values, dtype=np.float64)
    return float(x.mean()), float(x.std(ddof=1) / np.sqrt(len(x))) if len(x) > 1 else float("nan")


def aggregate(records: list[dict]) -> list[dict]:
    rows = []
    for name in [*VARIANTS, *REFERENCES]:
        runs = [r for r in records if r["name"] == name]
        if not runs:
            continue
        label = REFERENCES.get(name) or VARIANTS[name][0]
        row: dict[str, Any] = {"name": name, "variant": label, "seeds": [r["seed"] for r in runs]}
        for metric in METRICS:
            if name in REFERENCES:  # no training: the spread is over evaluation episodes
                row[metric] = mean_se(runs[0]["evaluation"][metric])
            else:
                row[metric] = mean_se([float(np.mean(r["evaluation"][metric])) for r in runs])
        speeds = [r["train_steps_per_second"] for r in runs if "train_steps_per_second" in r]
        row["train_steps_per_second"] = float(np.mean(speeds)) if speeds else None
        row["cpu_seconds"] = float(sum(r["cpu_seconds"] for r in runs))
        if name in VARIANTS:
            for metric in ("delay", "trip_time"):
                row[f"final_{metric}"] = mean_se([final(r, metric) for r in runs])
            curves = np.array([binned([t["delay"] for t in r["training"]]) for r in runs])
            with warnings.catch_warnings():  # a bin no training episode ended in (tiny budgets only) stays NaN
                warnings.simplefilter("ignore", RuntimeWarning)
                row["curve_mean"] = np.nanmean(curves, axis=0).tolist()
        rows.append(row)
    return rows


def final(record: dict, metric: str) -> float:
    """:return: ``metric`` over a run's last :data:`FINAL_EPISODES` training episodes, RESCO's "final" figure (its
    learners' policies act as in training, stochastically)"""
    return float(np.mean([t[metric] for t in record["training"][-FINAL_EPISODES:]]))


def binned(values: list[float]) -> list[float]:
    """:return: the mean of ``values`` (training episodes in order) in :data:`N_BINS` equal bins (NaN if empty)"""
    parts = np.array_split(np.asarray(values, dtype=np.float64), N_BINS)
    return [float(p.mean()) if len(p) else float("nan") for p in parts]


def compare(records: list[dict]) -> list[dict]:
    """Deco minus its counterparts in delay, paired per training seed on the same evaluation episodes."""
    by_key = {(r["name"], r["seed"]): r for r in records}
    out = []
    for deco, other in COMPARISONS:
        seeds = sorted(s for (n, s) in by_key if n == deco and (other, s) in by_key)
        if not seeds:
            continue
        diffs = [
            float(
                np.mean(
                    np.subtract(by_key[(deco, s)]["evaluation"]["delay"], by_key[(other, s)]["evaluation"]["delay"])
                )
            )
            for s in seeds
        ]
        finals = [final(by_key[(deco, s)], "delay") - final(by_key[(other, s)], "delay") for s in seeds]
        out.append(
            {
                "a": VARIANTS[deco][0],
                "b": VARIANTS[other][0],
                "seeds": seeds,
                "delay_diff_per_seed": diffs,
                "delay_diff": mean_se(diffs),
                "final_delay_diff_per_seed": finals,
                "final_delay_diff": mean_se(finals),
            }
        )
    return out


#: One colour per kind of learner; Q-variants solid, V-variants dashed.
FAMILY_COLOURS = {
    "deco": "tab:blue",
    "deco_kappa": "tab:brown",
    "deco_terms": "tab:olive",
    "deco_terms_qest": "tab:cyan",
    "deco_terms_obs": "tab:gray",
    "deco_obs": "black",
    "deco_oracle": "tab:pink",
    "decentral": "tab:orange",
    "central": "tab:green",
    "independent": "tab:red",
    "independent_nbr": "tab:purple",
}


def plot(rows: list[dict], net: str, budget: int, path: str) -> None:
    fig, (left, right) = plt.subplots(1, 2, figsize=(15, 7))
    x = (np.arange(N_BINS) + 0.5) * budget / N_BINS
    learners = [r for r in rows if r["name"] in VARIANTS]
    for row in learners:
        if row.get("curve_mean"):
            colour = FAMILY_COLOURS[row["name"][1:]]
            ls = "-" if row["name"].startswith("q") else "--"
            left.plot(x, row["curve_mean"], lw=1.5, color=colour, ls=ls, label=row["variant"])
    for row in rows:
        if row["name"] in REFERENCES:
            ls = ":" if row["name"] == "max_pressure" else "-."
            left.axhline(row["delay"][0], color="black", ls=ls, lw=1, label=row["variant"])
    left.set(xlabel="joint env steps", ylabel="delay of training episodes (s), mean over seeds", title=net)
    left.set_yscale("log")
    left.yaxis.set_major_formatter(ScalarFormatter())
    left.yaxis.set_minor_formatter(ScalarFormatter())
    left.legend(fontsize=7)
    left.grid(alpha=0.3, which="both")
    # Per learner: the last training episodes (stochastic policies, RESCO's "final" figure) and the greedy
    # policies on the references' SUMO seeds; per reference its one evaluation.
    names = [r["variant"] for r in rows]
    ys = np.arange(len(rows))
    final_delay = [r["final_delay"] if "final_delay" in r else r["delay"] for r in rows]
    greedy = [r["delay"] if r["name"] in VARIANTS else (np.nan, np.nan) for r in rows]
    for values, offset, colour, label in (
        (final_delay, -0.2, "tab:blue", f"last {FINAL_EPISODES} training episodes (references: their evaluation)"),
        (greedy, 0.2, "tab:gray", "greedy policies"),
    ):
        means = [v[0] for v in values]
        errs = [0.0 if np.isnan(v[1]) else v[1] for v in values]
        right.barh(ys + offset, means, height=0.4, xerr=errs, color=colour, label=label)
    for i, (algo, figures) in enumerate(RESCO_PUBLISHED.get(net, {}).items()):
        right.axvline(figures["delay"], color=f"C{i + 1}", ls="--", lw=1, label=f"RESCO {algo}")
    right.set_yticks(ys, names)
    right.set_xscale("log")
    right.xaxis.set_major_formatter(ScalarFormatter())
    right.set(xlabel="delay (s), mean ± SE over seeds", title="ours (bars) and RESCO's published final figures (lines)")
    right.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=3)
    right.invert_yaxis()
    fig.tight_layout()
    fig.savefig(path, dpi=120, bbox_inches="tight")  # the legend below the bars reaches past the panel
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--net", default="grid4x4", choices=["grid4x4", "arterial4x4"])
    parser.add_argument("--budget", type=int, default=72_000, help="joint env steps per run (720 per hour)")
    parser.add_argument("--num-seconds", type=int, default=3600, help="simulated seconds per episode")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--variants", nargs="*", choices=list(VARIANTS), default=list(VARIANTS))
    parser.add_argument("--references", nargs="*", choices=list(REFERENCES), default=list(REFERENCES))
    parser.add_argument(
        "--reward-fn", default=DEFAULT_REWARD, choices=REWARD_FNS, help="sumo-rl's reward of each signal"
    )
    parser.add_argument("--normalize", action="store_true", help="the learners' normalize=True")
    parser.add_argument("--alpha", type=float, default=0.9, help="spatial discount of the neighbourhood rewards")
    parser.add_argument("--kappa", type=int, default=1, help="hops of the κ-hop estimators")
    parser.add_argument("--n-envs", type=int, default=1, help="env copies (with libsumo, one worker process each)")
    parser.add_argument("--n-steps", type=int, default=128, help="rollout steps per copy")
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--save-teams", action="store_true")
    parser.add_argument("--jobs", type=int, default=2, help="runs in parallel (one process each)")
    parser.add_argument("--out", default="results/traffic")
    parser.add_argument("--include", nargs="*", default=[], help="study JSONs whose runs are reported, not rerun")
    args = parser.parse_args()

    common = {
        k: getattr(args, k)
        for k in (
            "net",
            "budget",
            "num_seconds",
            "reward_fn",
            "normalize",
            "alpha",
            "kappa",
            "n_envs",
            "n_steps",
            "eval_episodes",
            "save_teams",
            "out",
        )
    }
    jobs = [{**common, "name": r, "seed": 0} for r in args.references]
    jobs += [{**common, "name": v, "seed": s} for s in args.seeds for v in args.variants]
    included = included_runs(
        args.include,
        {(job["name"], job["seed"]): job_settings(job) for job in jobs},
        key=lambda record: (record["name"], record["seed"]),
        check=check_settings,
    )
    start = time.time()
    with ProcessPoolExecutor(max_workers=args.jobs, mp_context=get_context("spawn")) as pool:
        ran = iter(pool.map(one_run, [job for job in jobs if (job["name"], job["seed"]) not in included]))
        records = [included.get((job["name"], job["seed"])) or next(ran) for job in jobs]
    wall = time.time() - start
    rows, comparisons = aggregate(records), compare(records)
    result = {
        "args": vars(args),
        "code": code_version(),
        "wall_seconds_this_invocation": wall,
        "variants": rows,
        "comparisons": comparisons,
        "resco_published": RESCO_PUBLISHED.get(args.net),
        "runs": records,
    }
    os.makedirs(args.out, exist_ok=True)
    stem = os.path.join(args.out, f"traffic_{args.net}")
    write_json(stem + ".json", result)
    plot(rows, args.net, args.budget, stem + ".png")

    print(
        f"\n{args.net}, {args.reward_fn} rewards, {args.num_seconds} s episodes, {args.budget} joint steps per run, "
        f"seeds {args.seeds}, "
        f"{args.eval_episodes} evaluation episodes (SUMO seeds {EVAL_SEED}+)"
    )
    print(f"{'variant':<38}{'delay (s)':>16}{'trip time (s)':>17}{'waiting (s)':>15}{'return':>15}{'steps/s':>9}")
    for row in rows:
        cells = "".join(f"{row[m][0]:>9.2f} ± {row[m][1]:<5.2f}" for m in METRICS)
        speed = "" if row["train_steps_per_second"] is None else f"{row['train_steps_per_second']:.1f}"
        print(f"{row['variant']:<38}{cells}{speed:>8}")
    print(f"\nTraining episodes (stochastic policies), the last {FINAL_EPISODES} of each run; mean ± SE over seeds")
    print(f"{'variant':<38}{'delay (s)':>16}{'trip time (s)':>17}")
    for row in rows:
        if "final_delay" in row:
            cells = "".join(f"{row[m][0]:>9.2f} ± {row[m][1]:<5.2f}" for m in ("final_delay", "final_trip_time"))
            print(f"{row['variant']:<38}{cells}")
    print("\nRESCO published (delay / trip time, s; final = mean of the last 10 episodes, best = best episode)")
    for algo, figures in RESCO_PUBLISHED.get(args.net, {}).items():
        best = f", best {figures['delay_best']:.2f}" if "delay_best" in figures else ""
        trip = "" if figures["trip_time"] is None else f" / {figures['trip_time']:.2f}"
        print(f"  {algo:<18} {figures['delay']:.2f}{trip}{best}")
    if not comparisons:
        print(
            "\nNo A − B comparison: each pairs Q-Deco or V-Deco with a counterpart (or its κ-hop variant) on the "
            "same training seeds, and these runs hold no such pair"
        )
    titles = {
        "delay_diff": "A − B in delay (s), paired per training seed on the same evaluation episodes; mean ± SE over "
        "seeds",
        "final_delay_diff": f"The same in the delay of the last {FINAL_EPISODES} training episodes, per training seed",
    }
    for key, title in titles.items() if comparisons else ():
        print(f"\n{title}")
        for c in comparisons:
            per_seed = ", ".join(f"{d:+.2f}" for d in c[f"{key}_per_seed"])
            print(f"  {c['a']:<26} − {c['b']:<36} {per_seed:<28} {c[key][0]:+.2f} ± {c[key][1]:.2f}")
    cpu = sum(r["cpu_seconds"] for r in records)
    print(
        f"\nCPU time of all runs {cpu / 60:.1f} min; this invocation {wall / 60:.1f} min wall; wrote {stem}.json/.png"
    )


if __name__ == "__main__":
    main()
