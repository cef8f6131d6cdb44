"""CACC platoons (Chu et al., ICLR 2020): every learner of the library, and the field's answers, over seeds.

The test bed is :mod:`sb3_deco_envs.cacc` (8 vehicles, 4 OVM settings per vehicle, private rewards on each vehicle's own
headway, speed and acceleration, a collision penalty, 60 s episodes of 0.1 s steps) in its two scenarios::

    python examples/cacc_study.py --budget 300000 --seeds 0 1 2                 # everything, both scenarios
    python examples/cacc_study.py --scenarios slowdown --variants qdeco vindependent_nbr --seeds 0 1 2
    python examples/cacc_study.py --budget 2048 --seeds 0 --eval-episodes 2 --out /tmp/cacc   # a smoke run
    python examples/cacc_study.py --report-only --out results/cacc_study   # the table of the runs saved so far

Learners: Q-Deco and V-Deco, their Decentral, Central and Independent counterparts, independent learners on spatially
discounted neighbourhood rewards ``r^i + alpha * sum_{j in N(i)} r^j`` (Chu et al.'s cooperation factor; ``--alpha``,
:mod:`sb3_deco_envs.neighbourhood_reward`), Deco with a kappa-hop reward estimator (``estimator_kappa``, ``--kappa``),
Deco on the reward estimate as a sum of per-agent terms (``EstimatorConfig(form="terms")``, the terms reading the
vehicles within ``--kappa`` hops), Q-Deco with Eq. 5 as the paper writes it (``q_advantage="critic"``: the
critic's own ``Q(s, a^i)`` as its first term, where the default takes its TD(lambda) target), and Q-Deco and V-Deco on
the true team reward in place of their estimate (``qdeco_oracle``, ``vdeco_oracle``, from ``oracle_learners``: they
read every vehicle's reward).
Non-learning references on the same evaluation episodes: each constant OVM setting (``ovm(0.5, 0.5)`` is the full
optimal-velocity model) and the uniform random policy.

Every learner trains with one preset (below) on the batched :class:`sb3_deco_envs.cacc_vec.VectorCACC` (equal to the
``ParallelEnv`` step by step; ``--backend parallel`` steps ``CACCEnv`` copies), rewards scaled by
``--reward-scale`` (the published learners divide by 800), graph :func:`sb3_deco_envs.cacc.cacc_graph`
(``--hops``). It is then evaluated with its policies' modes on ``--eval-episodes`` episodes of the unscaled env, reset
with seeds ``eval_seed + k`` for every learner and reference, so comparisons are paired. Per episode:

- *team return*: ``sum_t mean_i r^i`` as trained (soft penalty included), unscaled;
- *collided*: whether the platoon crashed;
- *headway / speed error*: mean over the live steps (up to the crash) of ``mean_i |h_i - h*|``, ``mean_i |v_i - v*|``;
- *R_bar*: the published evaluation metric, the mean over an episode's steps of ``sum_i r^i`` without the soft
  penalty, the episode cut at the next multiple of 60 steps after a crash as the published code does (with
  ``--on-collision terminate`` the episode, and so ``R_bar``, ends at the crash instead).

A run whose record exists is read back, so an interrupted study resumes, and so is one found in a study JSON passed to
``--include`` (``docs/studies/data/`` keeps the runs the documentation reports), if it was run with the same
settings. Writes ``cacc_study.json`` (runs, summaries mean ± SE over seeds, paired comparisons, the published
figures) and ``cacc_study.png`` (training curves and evaluation returns) to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import oracle_learners  # noqa: E402
import torch as th  # noqa: E402
from study_records import included_runs  # noqa: E402

import sb3_deco  # noqa: E402
from sb3_deco_envs import cacc  # noqa: E402
from sb3_deco_envs.cacc_vec import VectorCACC  # noqa: E402
from sb3_deco_envs.neighbourhood_reward import neighbourhood_reward  # noqa: E402

#: key -> (label, algorithm class name in sb3_deco or oracle_learners, reward wrapper?, kappa-hop estimator?)
VARIANTS: dict[str, tuple[str, str, bool, bool]] = {
    "qdeco": ("Q-Deco", "QDeco", False, False),
    "vdeco": ("V-Deco", "VDeco", False, False),
    "qdecentral": ("Q-Decentral", "QDecentral", False, False),
    "vdecentral": ("V-Decentral", "VDecentral", False, False),
    "qcentral": ("Q-Central", "QCentral", False, False),
    "vcentral": ("V-Central", "VCentral", False, False),
    "qindependent": ("Q-Independent", "QIndependent", False, False),
    "vindependent": ("V-Independent", "VIndependent", False, False),
    "qindependent_nbr": ("Q-Independent, nbr. reward", "QIndependent", True, False),
    "vindependent_nbr": ("V-Independent, nbr. reward", "VIndependent", True, False),
    "qdeco_k": ("Q-Deco, kappa-hop", "QDeco", False, True),
    "vdeco_k": ("V-Deco, kappa-hop", "VDeco", False, True),
    "qdeco_eq5": ("Q-Deco, Eq. 5 as written", "QDeco", False, False),
    "qdeco_k_eq5": ("Q-Deco, kappa-hop, Eq. 5 as written", "QDeco", False, True),
    "qdeco_terms": ("Q-Deco, per-agent terms", "QDeco", False, False),
    "vdeco_terms": ("V-Deco, per-agent terms", "VDeco", False, False),
    "qdeco_terms_dc4": ("Q-Deco, per-agent terms, decomposed critic, 4 critic-only epochs", "QDeco", False, False),
    "qdeco_terms_qest": ("Q-Deco, per-agent terms, the step from the estimate", "QDeco", False, False),
    "qdeco_terms_obs": ("Q-Deco, per-agent terms, critic on the own observation", "QDeco", False, False),
    "qdeco_oracle": ("Q-Deco on the true r̄ (oracle)", "QDecoOnTeamReward", False, False),
    "vdeco_oracle": ("V-Deco on the true r̄ (oracle)", "VDecoOnTeamReward", False, False),
}
#: Each variant's learner options beyond the presets: Eq. 5 with the critic's own Q(s, a^i) as its first term; the
#: state-value-plus-own-action-advantage critic with 4 critic-only epochs per rollout; the step's counterfactual from
#: the reward estimate and the critic for what follows (``q_advantage="estimate"``); the critic on the vehicle's own
#: observation in place of the global state (``critic_input="obs"``).
OPTIONS: dict[str, dict[str, Any]] = {
    "qdeco_eq5": {"q_advantage": "critic"},
    "qdeco_k_eq5": {"q_advantage": "critic"},
    "qdeco_terms_dc4": {"policy_kwargs": {"critic_architecture": "decomposed"}, "critic_epochs": 4},
    "qdeco_terms_qest": {"q_advantage": "estimate"},
    "qdeco_terms_obs": {"critic_input": "obs"},
}
#: The variants whose reward estimate is a sum of per-agent terms (``EstimatorConfig(form="terms")``, the terms
#: reading the vehicles within ``--kappa`` hops): their fit is the form's own (Adam), not the joint preset's SGD.
TERMS = ("qdeco_terms", "vdeco_terms", "qdeco_terms_dc4", "qdeco_terms_qest", "qdeco_terms_obs")
#: Deco against its counterparts, paired per seed on the evaluation episodes.
COMPARISONS = [
    (f"{f}deco", f"{f}{other}")
    for f in "qv"
    for other in ("decentral", "central", "independent", "independent_nbr", "deco_k")
] + [("qdeco", "qdeco_eq5"), ("qdeco_eq5", "qdecentral"), ("qdeco_k", "qdeco_k_eq5")]
COMPARISONS += [("qdeco_terms", "qdeco"), ("vdeco_terms", "vdeco")]
COMPARISONS += [("qdeco_terms_dc4", "qdeco_terms"), ("qdeco_terms_dc4", "qdeco"), ("qdeco_terms_dc4", "vindependent")]
COMPARISONS += [
    (f"qdeco_terms_{kind}", other) for kind in ("qest", "obs") for other in ("qdeco_terms", "qdeco", "vindependent")
]
COMPARISONS += oracle_learners.COMPARISONS
#: One preset for every learner (the library's Spread preset; 128 steps x 8 copies per rollout).
PRESET: dict[str, Any] = dict(
    n_steps=128, batch_size=256, n_epochs=4, learning_rate=3e-4, critic_learning_rate=1e-3,
    gamma=0.99, gae_lambda=0.95, ent_coef=0.01,
)  # fmt: skip
#: Added for the learners with a reward estimator (Deco, Decentral): 32 fit steps, each then mixed, 8 mixing rounds.
ESTIMATOR_PRESET: dict[str, Any] = dict(
    estimator_learning_rate=0.1, estimator_epochs=8, consensus={"rounds": 40, "fit_blocks": 32}
)
#: The repository's own evaluation output (cts198859/deeprl_network, result_plot.ipynb, "CACC execution result:
#: summary", saved for cacc_slowdown): R_bar (mean per-step sum of the vehicles' rewards, evaluation mode) and
#: collided episodes out of 50. No catch-up output is saved there.
PUBLISHED = {
    "slowdown": {
        "IA2C": {"rbar": -2209.37, "collided": 50},
        "FPrint": {"rbar": -697.85, "collided": 8},
        "ConseNet (Zhang et al.'s consensus)": {"rbar": -1038.09, "collided": 23},
        "NeurComm": {"rbar": -934.73, "collided": 13},
        "CommNet": {"rbar": -950.84, "collided": 12},
        "DIAL": {"rbar": -1111.68, "collided": 16},
    }
}
METRICS = ("team_return", "collided", "headway_error", "speed_error", "rbar")
N_BINS = 20


def env_kwargs(job: dict, train: bool) -> dict[str, Any]:
    scale = job["reward_scale"] if train else 1.0
    return dict(scenario=job["scenario"], hops=job["hops"], on_collision=job["on_collision"], reward_scale=scale)


def episode_metrics(kwargs: dict[str, Any], act: Any, n_episodes: int, seed: int) -> dict[str, list[float]]:
    """
    Run ``n_episodes`` whole episodes at once on :class:`~sb3_deco_envs.cacc_vec.VectorCACC` (copy ``k`` reset with
    ``seed + k``, the episode ``cacc.parallel_env(**kwargs).reset(seed=seed + k)`` gives, tested equal) and return
    the per-episode metrics (module doc).

    :param act: agent -> ``(n_episodes, obs_dim)`` observations to agent -> ``(n_episodes,)`` actions
    """
    env = VectorCACC(num_envs=n_episodes, **kwargs)
    hold = env.cfg.collision_hold_steps
    obs, _ = env.reset(seed=seed)
    live = np.ones(n_episodes, dtype=bool)  # until each copy's first episode ends
    ret, length = np.zeros(n_episodes), np.zeros(n_episodes, dtype=np.int64)
    crash = np.zeros(n_episodes, dtype=np.int64)  # the step of the crash, 0 if none
    test: list[np.ndarray] = []
    errors = np.zeros((n_episodes, 2))
    while live.any():
        obs, rewards, _, _, info = env.step(act(obs))
        length += live
        ret += live * np.mean([rewards[a] for a in env.possible_agents], axis=0)
        test.append(np.where(live, info["test_reward"], np.nan))
        driving = live & (crash == 0)  # steps up to and including the crash
        errors += driving[:, None] * np.stack([info["headway_error"], info["speed_error"]], axis=1)
        crash = np.where(driving & (info["collision"] > 0), length, crash)
        live &= ~info["done"]
    live_steps = np.where(crash > 0, crash, length)
    # The published code ends a crashed episode at the next multiple of its 60-step batches.
    cut = np.where(crash > 0, np.minimum(length, -(-crash // hold) * hold), length)
    tests = np.stack(test, axis=1)
    rbar = [float(np.mean(tests[k, : cut[k]])) for k in range(n_episodes)]
    return {
        "team_return": ret.tolist(),
        "collided": (crash > 0).astype(float).tolist(),
        "headway_error": (errors[:, 0] / live_steps).tolist(),
        "speed_error": (errors[:, 1] / live_steps).tolist(),
        "rbar": rbar,
    }


def summarise(per_episode: dict[str, list[float]]) -> dict[str, float]:
    return {m: float(np.mean(v)) for m, v in per_episode.items()}


def curve(monitor: str, budget: int, scale: float) -> list[float | None]:
    """Mean unscaled team return (the monitor's score) of the training episodes ending in each of N_BINS bins."""
    with open(monitor) as f:
        lines = f.read().splitlines()[2:]  # a JSON header line, then the column names
    if not lines:  # no training episode ended (tiny budgets)
        return [None] * N_BINS
    rows = np.array([[float(x) for x in line.split(",")] for line in lines], ndmin=2)
    bins = np.minimum((np.cumsum(rows[:, 1]) * N_BINS / budget).astype(int), N_BINS - 1)
    return [float(rows[bins == b, 3].mean() / scale) if (bins == b).any() else None for b in range(N_BINS)]


#: What a run's record must have been run with to be read back instead of trained again.
RUN_SETTINGS = (
    "budget", "alpha", "kappa", "hops", "on_collision", "reward_scale", "n_envs", "backend", "eval_episodes",
    "eval_seed",
)  # fmt: skip


def job_settings(job: dict) -> dict:
    """:return: the settings that a record of ``job`` must have been run with"""
    return {k: job[k] for k in RUN_SETTINGS}


def check_settings(saved: dict, settings: dict, where: str) -> None:
    """Refuses a record run with other settings than ``settings``."""
    if saved.get("settings") != settings:
        raise ValueError(
            f"{saved['label']} on {saved['scenario']}, seed {saved['seed']}, was run with {saved.get('settings')}, "
            f"not {settings}: {where}"
        )


def run_key(record: dict) -> tuple[str, str, int]:
    """:return: the (scenario, variant, seed) of a job or record"""
    return record["scenario"], record["variant"], record["seed"]


def one_run(job: dict) -> dict:
    """Train, save and evaluate one (scenario, variant, seed); read back where its record exists."""
    out = os.path.join(job["out"], "runs", f"{job['scenario']}_{job['variant']}_seed{job['seed']}")
    path = os.path.join(out, "record.json")
    if os.path.exists(path):
        with open(path) as f:
            saved = json.load(f)
        check_settings(saved, job_settings(job), f"{path}: pass another --out, or remove it")
        return saved
    # One torch thread: these networks are small, and evaluation's batched predict otherwise spreads each tiny
    # matrix product over threads (100x slower on a loaded 2-core machine).
    th.set_num_threads(1)
    label, algo_name, nbr, kappa = VARIANTS[job["variant"]]
    graph = cacc.cacc_graph(8, job["hops"])
    kw = env_kwargs(job, train=True)
    env: Any = (
        VectorCACC(num_envs=job["n_envs"], **kw) if job["backend"] == "vector" else (lambda: cacc.parallel_env(**kw))
    )
    if nbr:
        inner = env
        env = (
            neighbourhood_reward(inner, graph, job["alpha"])
            if job["backend"] == "vector"
            else (lambda: neighbourhood_reward(inner(), graph, job["alpha"]))
        )
    algo = oracle_learners.learner_class(algo_name)
    params = dict(PRESET, **(ESTIMATOR_PRESET if algo.uses_reward_estimator else {}))
    if job["variant"] in TERMS:
        params = dict(PRESET, consensus=ESTIMATOR_PRESET["consensus"], estimator={"form": "terms"})
    config = {"monitor_dir": out, **({"estimator_kappa": job["kappa"]} if kappa or job["variant"] in TERMS else {})}
    extra = OPTIONS.get(job["variant"], {})
    cpu, wall = time.process_time(), time.time()
    team = sb3_deco.DecoTeam(algo, env, graph, n_envs=job["n_envs"], seed=job["seed"], config=config, **extra, **params)
    team.learn(job["budget"])
    team.save(os.path.join(out, "team"))
    train_cpu = time.process_time() - cpu
    act = lambda obs: team.predict(obs, deterministic=True)[0]  # noqa: E731
    per_episode = episode_metrics(env_kwargs(job, False), act, job["eval_episodes"], job["eval_seed"])
    record = {
        "variant": job["variant"], "label": label, "scenario": job["scenario"], "seed": job["seed"],
        "budget": job["budget"], "settings": job_settings(job), "train_cpu_seconds": train_cpu,
        "cpu_seconds": time.process_time() - cpu,
        "wall_seconds": time.time() - wall,
        "curve": curve(os.path.join(out, "team.monitor.csv"), job["budget"], job["reward_scale"]),
        "evaluation": summarise(per_episode), "episodes": per_episode,
    }  # fmt: skip
    with open(path, "w") as f:
        json.dump(record, f, indent=2)
    return record


def references(job: dict) -> dict[str, dict]:
    """The non-learning references of one scenario on the evaluation episodes (read back where saved)."""
    kwargs, n, seed = env_kwargs(job, False), job["eval_episodes"], job["eval_seed"]
    settings = {**kwargs, "eval_episodes": n, "eval_seed": seed}
    path = os.path.join(job["out"], f"references_{job['scenario']}.json")
    if os.path.exists(path):
        with open(path) as f:
            saved = json.load(f)
        if saved.get("settings") == settings:
            return saved["references"]
    out = {}
    for k, (alpha, beta) in enumerate(cacc.PUBLISHED_ACTIONS):
        act = lambda obs, k=k: {a: np.full(n, k) for a in obs}  # noqa: E731
        out[f"ovm({alpha}, {beta})"] = episode_metrics(kwargs, act, n, seed)
    rng = np.random.default_rng(seed)
    uniform = lambda obs: {a: rng.integers(len(cacc.PUBLISHED_ACTIONS), size=n) for a in obs}  # noqa: E731
    out["uniform random"] = episode_metrics(kwargs, uniform, n, seed)
    with open(path, "w") as f:
        json.dump({"settings": settings, "references": out}, f, indent=2)
    return out


def mean_se(values: list[float]) -> tuple[float, float]:
    x = np.asarray(values, dtype=float)
    return float(x.mean()), float(x.std(ddof=1) / np.sqrt(len(x))) if len(x) > 1 else float("nan")


def aggregate(records: list[dict], scenario: str) -> list[dict]:
    rows = []
    for key, (label, *_rest) in VARIANTS.items():
        runs = [r for r in records if r["variant"] == key and r["scenario"] == scenario]
        if not runs:
            continue
        row: dict[str, Any] = {"variant": key, "label": label, "seeds": [r["seed"] for r in runs]}
        for m in METRICS:
            row[m], row[f"{m}_se"] = mean_se([r["evaluation"][m] for r in runs])
        curves = np.array([[np.nan if v is None else v for v in r["curve"]] for r in runs], dtype=float)
        seen = ~np.isnan(curves).all(axis=0)
        row["curve_mean"] = [float(np.nanmean(curves[:, b])) if seen[b] else None for b in range(N_BINS)]
        row["cpu_seconds"] = float(sum(r["cpu_seconds"] for r in runs))
        rows.append(row)
    return rows


def compare(records: list[dict], scenario: str) -> list[dict]:
    """Deco minus each counterpart on the team return: per seed, paired over the shared evaluation episodes."""
    by = {(r["variant"], r["seed"]): r for r in records if r["scenario"] == scenario}
    out = []
    for a, b in COMPARISONS:
        seeds = sorted(s for (v, s) in by if v == a and (b, s) in by)
        if not seeds:
            continue
        diffs = [
            float(np.mean(np.subtract(by[(a, s)]["episodes"]["team_return"], by[(b, s)]["episodes"]["team_return"])))
            for s in seeds
        ]
        mean, se = mean_se(diffs)
        out.append(
            {"a": VARIANTS[a][0], "b": VARIANTS[b][0], "seeds": seeds, "per_seed": diffs, "mean": mean, "se": se}
        )
    return out


def plot(summary: dict, budget: int, path: str) -> None:
    scenarios = list(summary)
    n_rows = max(len(summary[sc]["variants"]) + len(summary[sc]["references"]) for sc in scenarios)
    fig, axes = plt.subplots(2, len(scenarios), figsize=(7 * len(scenarios) + 4, 6 + 0.22 * n_rows), squeeze=False)
    x = (np.arange(N_BINS) + 0.5) * budget / N_BINS
    # One colour per variant in every panel: tab20's twenty, then Dark2's eight (the default cycle repeats after ten).
    palette = [*plt.get_cmap("tab20").colors, *plt.get_cmap("Dark2").colors]
    assert len(VARIANTS) <= len(palette), "more variants than colours"
    order = {key: i for i, key in enumerate(VARIANTS)}
    handles: dict[str, Any] = {}  # one legend for every panel: scenarios may hold different variants
    for col, scenario in enumerate(scenarios):
        rows, refs = summary[scenario]["variants"], summary[scenario]["references"]
        ax = axes[0, col]
        for row in rows:
            if any(v is not None for v in row["curve_mean"]):
                style = "--" if row["variant"].startswith("v") else "-"
                mean = np.array(row["curve_mean"], dtype=float)
                colour = palette[order[row["variant"]]]
                (handles[row["label"]],) = ax.plot(x, mean, lw=1.5, ls=style, marker="o", ms=3, color=colour)
        for name in ("ovm(0.5, 0.5)", "uniform random"):
            line = ax.axhline(refs[name]["team_return"], color="k", ls=":" if "random" in name else "-.", lw=1)
            handles[name] = line
        ax.set(title=f"{scenario}: training episodes", xlabel="joint env steps", ylabel="team return (mean over seeds)")
        ax.set_xlim(0, budget)
        ax.set_yscale("symlog", linthresh=1e4)
        ax = axes[1, col]
        labels = [r["label"] for r in rows] + list(refs)
        values = [r["team_return"] for r in rows] + [refs[n]["team_return"] for n in refs]
        errors = [r["team_return_se"] for r in rows] + [0.0] * len(refs)
        ax.barh(labels, values, xerr=np.nan_to_num(errors), color=["tab:blue"] * len(rows) + ["tab:gray"] * len(refs))
        ax.set_xscale("symlog", linthresh=1e4)
        ax.set(title=f"{scenario}: evaluation team return (mean ± SE over seeds)", xlabel="team return")
        ax.tick_params(axis="y", labelsize=7)
    fig.tight_layout(rect=(0, 0, 1 - 3.5 / fig.get_figwidth(), 1))
    fig.legend(list(handles.values()), list(handles), loc="upper right", fontsize=7)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def print_tables(summary: dict) -> None:
    widths = (24, 16, 16, 16, 20)

    def line(name: str, cells: list[str]) -> str:
        return f"{name:<30}" + "".join(f"{c:>{w}}" for c, w in zip(cells, widths, strict=True))

    for scenario, part in summary.items():
        print(f"\nCACC {scenario} (8 vehicles): mean ± SE over seeds of per-seed means over the evaluation episodes")
        print(line("learner", ["team return", "collided", "headway err", "speed err", "R_bar"]))
        for row in part["variants"]:
            print(line(row["label"], [f"{row[m]:.4g} ± {row[m + '_se']:.2g}" for m in METRICS]))
        for name, ref in part["references"].items():
            print(line(name, [f"{ref[m]:.4g}" for m in METRICS]))
        for c in part["comparisons"]:
            print(f"  {c['a']} - {c['b']}: {c['mean']:+.4g} ± {c['se']:.2g} (team return, paired, seeds {c['seeds']})")
        for name, pub in PUBLISHED.get(scenario, {}).items():
            print(f"  published {name}: R_bar {pub['rbar']}, collided {pub['collided']}/50 episodes")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--budget", type=int, default=300_000, help="joint env steps per run")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--scenarios", nargs="+", choices=cacc.SCENARIOS, default=list(cacc.SCENARIOS))
    parser.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=list(VARIANTS))
    parser.add_argument("--alpha", type=float, default=0.8, help="spatial discount of the neighbourhood rewards")
    parser.add_argument("--kappa", type=int, default=1, help="hops of the kappa-hop estimator")
    parser.add_argument("--hops", type=int, default=1, help="communication graph: vehicles this close (1 published)")
    parser.add_argument("--on-collision", choices=cacc.COLLISION_MODES, default="hold")
    parser.add_argument("--reward-scale", type=float, default=1 / 800, help="training rewards are multiplied by it")
    parser.add_argument("--n-envs", type=int, default=8)
    parser.add_argument("--backend", choices=["vector", "parallel"], default="vector")
    parser.add_argument("--eval-episodes", type=int, default=50, help="the published evaluation used 50")
    parser.add_argument("--eval-seed", type=int, default=10_000, help="episode k is reset with eval_seed + k")
    parser.add_argument("--jobs", type=int, default=1, help="runs in parallel (one torch thread each)")
    parser.add_argument("--out", default="results/cacc_study")
    parser.add_argument("--report-only", action="store_true", help="train nothing: report the runs already saved")
    parser.add_argument("--include", nargs="*", default=[], help="study JSONs whose runs are reported, not rerun")
    args = parser.parse_args()
    os.makedirs(args.out, exist_ok=True)
    common = {k: getattr(args, k) for k in ("budget", "alpha", "kappa", "hops", "on_collision", "reward_scale",
                                            "n_envs", "backend", "eval_episodes", "eval_seed", "out")}  # fmt: skip
    jobs = [
        {**common, "scenario": sc, "variant": v, "seed": s} for sc in args.scenarios for v in args.variants
        for s in args.seeds
    ]  # fmt: skip
    included = included_runs(args.include, {run_key(j): job_settings(j) for j in jobs}, run_key, check_settings)
    if args.report_only:
        saved = os.path.join(args.out, "runs", "{scenario}_{variant}_seed{seed}", "record.json")
        jobs = [j for j in jobs if run_key(j) in included or os.path.exists(saved.format(**j))]
    start = time.time()
    to_run = [j for j in jobs if run_key(j) not in included]
    if args.jobs > 1:
        with ProcessPoolExecutor(max_workers=args.jobs, mp_context=get_context("spawn")) as pool:
            ran = iter(list(pool.map(one_run, to_run)))
    else:
        ran = iter([one_run(j) for j in to_run])
    records = [included.get(run_key(j)) or next(ran) for j in jobs]
    summary = {}
    for sc in args.scenarios:
        refs = {name: summarise(m) for name, m in references({**common, "scenario": sc}).items()}
        summary[sc] = {
            "variants": aggregate(records, sc), "references": refs, "comparisons": compare(records, sc),
            "published": PUBLISHED.get(sc, {}),
        }  # fmt: skip
    result = {
        "settings": common, "seeds": args.seeds, "preset": PRESET, "estimator_preset": ESTIMATOR_PRESET,
        "wall_seconds_this_invocation": time.time() - start,
        "cpu_seconds_all_runs": float(sum(r["cpu_seconds"] for r in records)), "summary": summary, "runs": records,
    }  # fmt: skip
    with open(os.path.join(args.out, "cacc_study.json"), "w") as f:
        json.dump(result, f, indent=2)
    plot(summary, args.budget, os.path.join(args.out, "cacc_study.png"))
    print_tables(summary)
    cpu_min = result["cpu_seconds_all_runs"] / 60
    print(f"\nCPU time of all runs {cpu_min:.1f} min; wrote {args.out}/cacc_study.json and cacc_study.png")


if __name__ == "__main__":
    main()
