"""The paper's Sec. 5.1 experiment (Fig. 1-4): the random networked MDP with linear function approximation.

N=10 agents, |S|=10, binary actions; Boltzmann policies linear in f(s, a^i) (L=6), linear reward estimators on
φ(s, a) (K=12), linear critics on ϕ(s) (D=5): Q̃ on ϕ(s) ⊗ onehot(a^i), joint Q on φ(s, a), V on ϕ(s). C_t is
drawn i.i.d. each iteration (each edge of a random connected graph drops with probability 0.3, Metropolis
weights on the rest, so C_t stays doubly stochastic). Online: one env step per iteration, α_t = cα/t^0.85 for the
critic, μ and λ, β_t = cβ/t^0.95 for the actor, through the algorithm classes' batched linear path
(:class:`sb3_deco.contrib.linear.batched_team.BatchedLinearTeam`, tested equal to the per-agent SB3 path)::

    python examples/linear_random_mdp.py --setting paper --seeds 0 1 2 3 4 --out results/linear_paper
    python examples/linear_random_mdp.py --setting tuned --seeds 0 1 2 3 4 --out results/linear_tuned
    python examples/linear_random_mdp.py --sweep --seeds 0 1 2 3 4 --out results/linear_sweep
    python examples/linear_random_mdp.py --feature-study --seeds 0 1 2 3 4 --out results/linear_features

Seed k is both the MDP instance and the run's seed. Each run records the exact J(π_t) of its current policies,
and the report compares it with J(uniform), J* (best centralised policy) and the ceiling of the linear policy
class (exact gradient ascent on J(θ)). ``DIR/results.json`` holds one record per variant and seed: ``variant``,
``seed``, the final exact ``J``, ``J_star``, ``J_uniform``, ``J_ceiling`` and the final per-agent action
probabilities ``policies[i][s][a]``, with the curves and the value errors after 3000 steps.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch as th  # noqa: E402

from sb3_deco import (  # noqa: E402
    QCentral,
    QDecentral,
    QDeco,
    QDecoJointCritic,
    QIndependent,
    VCentral,
    VDecentral,
    VDeco,
    VIndependent,
)
from sb3_deco.common.schedules import StepDecay  # noqa: E402
from sb3_deco.contrib.linear.batched_team import BatchedLinearTeam, squared_error_rate  # noqa: E402
from sb3_deco_envs import random_mdp  # noqa: E402
from sb3_deco_envs import random_mdp_exact as mdp_exact  # noqa: E402

VARIANTS = {
    "Q-Deco": QDeco,
    "Q-Central": QCentral,
    "Q-Decentral": QDecentral,
    "V-Deco": VDeco,
    "V-Central": VCentral,
    "V-Decentral": VDecentral,
    "Q-Independent": QIndependent,
    "V-Independent": VIndependent,
    # Q-Deco with Q-Central's critic class: what the truncated critic costs, apart from consensus.
    "Q-Deco-joint": QDecoJointCritic,
}
#: The variants of the paper's tables (Independent runs in --ablation).
PAPER_VARIANTS = ["Q-Deco", "Q-Central", "Q-Decentral", "V-Deco", "V-Central", "V-Decentral"]
#: --ablation: each option alone, the recommended pair, and all together. An option only runs on the
#: variants it changes (μ on r̂: Deco; NLMS: every λ or ζ; warm-up: every actor); Decentral and Independent run
#: the paper's listing only, except V-Decentral's NLMS, whose actor reads λ.
ABLATION_CONFIGS: dict[str, dict] = {
    "paper": {},
    "recommended": {"mu_source": "estimate", "estimator_step": "nlms"},
    "NLMS": {"estimator_step": "nlms"},
    "mu on r̂": {"mu_source": "estimate"},
    "warm-up": {"actor_warmup_steps": 1000},
    "all": {"mu_source": "estimate", "estimator_step": "nlms", "actor_warmup_steps": 1000},
}
RECOMMENDED = "recommended"
ABLATION_ITERATIONS = 6_000
#: iterations and step-size scales (α_t = cα / t^0.85, β_t = cβ / t^0.95). "tuned" comes from --sweep (README).
SETTINGS = {
    "paper": dict(iterations=3000, alpha_scale=1.0, beta_scale=1.0),
    "tuned": dict(iterations=30_000, alpha_scale=1.0, beta_scale=300.0),
    # Issue 13: the tuned scales on the realisable instance, with the recommended options, at the ablation's horizon.
    "realisable": dict(iterations=6_000, alpha_scale=1.0, beta_scale=300.0),
}
SWEEP_GRID = [(ca, cb) for ca in (0.3, 1.0) for cb in (30.0, 100.0, 300.0, 1000.0)]
#: The sweep scores each pair by the Central variants only, so that the choice does not favour Deco.
SWEEP_VARIANTS = ("Q-Central", "V-Central")
VALUE_STEP = 3000


@dataclass
class Run:
    variant: str
    seed: int
    iterations: int
    alpha_scale: float
    beta_scale: float
    n_agents: int = 10
    n_states: int = 10
    beta_offset: float = 0.0
    """t_0 of β_t = cβ / (t + t_0)^0.95 (0 is the paper's schedule)"""
    reward_features: int | None = None
    """K of the estimator's φ(s, a): None is the env's own table (K=12); 0 is tabular (one-hot (s, a))"""
    record_every: int = 100
    edge_drop_prob: float = 0.3
    connectivity: float = 0.4
    realisable: bool = False
    """the instance whose r̄ lies in the span of φ; False is the paper's"""
    mu_source: str = "reward"
    """"estimate": μ tracked on r̂ instead of r^i"""
    actor_warmup_steps: int = 0
    """iterations before the actor moves, whose schedule then starts afresh"""
    estimator_step: str = "sgd"
    """"nlms": normalised LMS for λ and ζ"""
    own_features: str = "policy"
    """V-Deco's R(s, a^i; ζ): on the policy's f(s, a^i) (the paper), or "tabular" one-hot (s, a^i)"""
    extra: dict = field(default_factory=dict)


def estimator_table(env: random_mdp.RandomNetworkedMDP, k: int | None, seed: int) -> np.ndarray:
    """The features of ``R(s, a; λ)``: the env's φ, a fresh ``U[0, 1]`` table of size K, or one-hot (tabular, K=0)."""
    if k is None:
        return env.reward_features_flat
    s, j = env.n_states, env.n_joint_actions
    if k == 0:
        return np.eye(s * j).reshape(s, j, s * j)
    # Scaled so that E‖φ‖² is that of the paper's K=12: the LMS step α_t ‖φ‖² then falls below 2 (where the
    # fit stops diverging) at the same t for every K.
    return np.sqrt(12 / k) * np.random.default_rng([seed, k]).uniform(0.0, 1.0, size=(s, j, k))


def centred(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Relative values minus their mean under ``weights`` (average-reward values are defined up to a constant)."""
    return values - (values * weights).sum() / weights.sum()


def estimator_fit(team: BatchedLinearTeam, env: random_mdp.RandomNetworkedMDP, policies: np.ndarray) -> dict | None:
    """
    Every agent's ``R(s, a; λ^i)`` against ``r̄`` under the current policies' ``d_π(s) π(a | s)``: the mean squared
    error, the share of r̄'s on-policy variance explained (R²), and the gap between μ and the mean of ``r̂``.
    """
    estimates = team.estimator_tables()
    if estimates is None:
        return None
    d = mdp_exact.stationary_distribution(env, policies)
    weights = d[:, None] * mdp_exact.joint_policy_table(policies).reshape(env.n_states, -1)
    r_bar = env.team_mean_reward_flat
    err = ((estimates - r_bar) ** 2 * weights).sum(axis=(1, 2))
    variance = ((r_bar - (r_bar * weights).sum()) ** 2 * weights).sum()
    return {
        "estimator_mse_on_policy": float(err.mean()),
        # The critic's TD error is r̂ − μ: a gap between μ and the on-policy mean of r̂ is a bias it integrates.
        "mu_minus_mean_r_hat": float(np.mean(team.mu.numpy() - (estimates * weights).sum(axis=(1, 2)))),
        "estimator_r2_on_policy": float(1.0 - err.mean() / variance),
    }


def value_report(team: BatchedLinearTeam, env: random_mdp.RandomNetworkedMDP) -> dict:
    """Learned against exact values of the current policies, centred by ``d_π`` (and ``π``), as MAE and tables."""
    policies = team.policies()
    exact = mdp_exact.relative_values(env, policies)
    d = exact.stationary
    learned = team.critic_tables()
    algo = team.algo_class
    if algo.critic_kind == "v":
        truth = exact.v
        mine = np.array([centred(v, d) for v in learned])
        kind = "V(s)"
    elif algo.joint_critic:
        joint_pi = mdp_exact.joint_policy_table(policies).reshape(env.n_states, -1)
        weights = d[:, None] * joint_pi
        truth = exact.q.reshape(env.n_states, -1)
        mine = np.array([centred(q, weights) for q in learned])
        kind = "Q(s, a)"
    else:
        q_tilde = mdp_exact.truncated_q(env, policies, exact)
        mine = np.array([centred(q, d[:, None] * policies[i]) for i, q in enumerate(learned)])
        truth = np.array([centred(q, d[:, None] * policies[i]) for i, q in enumerate(q_tilde)])
        kind = "Q̃^i(s, a^i)"
    report = {
        "kind": kind,
        "learned_spread": float(learned.std()),
        "mae": float(np.abs(mine - truth).mean()),
        "exact_scale": float(np.abs(truth).mean()),
        "learned_mean_over_agents": mine.mean(axis=0).tolist() if mine[0].size <= 200 else None,
        "exact_mean_over_agents": (truth.mean(axis=0) if truth.ndim == mine.ndim else truth).tolist()
        if mine[0].size <= 200
        else None,
    }
    if algo.critic_kind == "q" and algo.joint_critic:
        # Comparable with Deco's Q̃: the learned joint Q truncated by the others' policies, per agent.
        shape = (env.n_states, *env.joint_shape)
        truncated = np.array(
            [
                mdp_exact.truncated_q(env, policies, mdp_exact.RelativeValues(0.0, d, exact.v, q.reshape(shape)))[i]
                for i, q in enumerate(mine)
            ]
        )
        report["truncated_learned_mean_over_agents"] = truncated.mean(axis=0).tolist()
        report["samples"] = {"learned": mine[0][:, :64].ravel().tolist(), "exact": truth[:, :64].ravel().tolist()}
    report.update(estimator_fit(team, env, policies) or {})
    return report


def env_kwargs(run: Run) -> dict:
    out: dict = {"n_agents": run.n_agents, "n_states": run.n_states}
    if run.realisable:
        out["realisable"] = True
    return out


def options(run: Run) -> dict:
    """The issue-13 options of the team that differ from the paper's listing."""
    out: dict = {}
    if run.mu_source != "reward":
        out["mu_source"] = run.mu_source
    if run.actor_warmup_steps:
        out["actor_warmup_steps"] = run.actor_warmup_steps
    if run.estimator_step != "sgd":
        out["estimator_step"] = run.estimator_step
    return out


def own_estimator_table(env: random_mdp.RandomNetworkedMDP, kind: str) -> np.ndarray | None:
    """The features of V-Deco's ``R(s, a^i; ζ)``: None (the policy's ``f``) or one-hot ``(s, a^i)``."""
    if kind == "policy":
        return None
    n, s, a = env.n_agents, env.n_states, env.n_actions
    return np.broadcast_to(np.eye(s * a).reshape(s, a, s * a), (n, s, a, s * a)).copy()


def one_run(run: Run) -> dict:
    th.set_num_threads(1)
    env = random_mdp.parallel_env(seed=run.seed, **env_kwargs(run))
    graph = random_mdp.random_connected_graph(run.n_agents, run.connectivity, seed=run.seed)
    ca, cb = run.alpha_scale, run.beta_scale
    team = BatchedLinearTeam(
        VARIANTS[run.variant],
        env,
        graph,
        learning_rate=StepDecay(cb, 0.95, run.beta_offset),
        critic_learning_rate=StepDecay(ca, 0.85),
        estimator_learning_rate=squared_error_rate(StepDecay(ca, 0.85)),  # Alg. 1's λ step with α_t
        mu_learning_rate=StepDecay(ca, 0.85),
        estimator_features=estimator_table(env, run.reward_features, run.seed),
        own_estimator_features=own_estimator_table(env, run.own_features),
        consensus_kwargs={"rounds": 1, "edge_drop_prob": run.edge_drop_prob},
        seed=run.seed,
        **options(run),
    )
    curve: dict[str, list] = {"t": [], "running_average": [], "J": [], "saturated": [], "estimator_r2": []}
    values: dict = {}

    start = time.time()
    for t in range(1, run.iterations + 1):
        team.step()
        if t % run.record_every == 0 or t == run.iterations:
            curve["t"].append(t)
            curve["running_average"].append(team.running_average_reward)
            policies = team.policies()
            curve["J"].append(mdp_exact.average_reward(env, policies))
            # Share of (agent, state) rows whose policy is near-deterministic: softmax steps vanish there.
            curve["saturated"].append(float((policies.max(axis=-1) > 0.99).mean()))
            fit = estimator_fit(team, env, policies)
            curve["estimator_r2"].append(None if fit is None else fit["estimator_r2_on_policy"])
        if t == min(VALUE_STEP, run.iterations):
            values.update(value_report(team, env))
    policies = team.policies()
    return {
        **asdict(run),
        # random_mdp.parallel_env(seed=seed, **env_kwargs) rebuilds the instance.
        "env_kwargs": env_kwargs(run),
        "options": {**options(run), **({"own_features": run.own_features} if run.own_features != "policy" else {})},
        "J": mdp_exact.average_reward(env, policies),
        "policies": policies.tolist(),
        "mu": team.mu.tolist(),
        "curve": curve,
        "values_at": min(VALUE_STEP, run.iterations),
        "values": values,
        "seconds": time.time() - start,
    }


REFERENCE_CACHE = "results/linear_references.json"


def references(seeds: list[int], n_agents: int, n_states: int, jobs: int, realisable: bool = False) -> dict[int, dict]:
    """J*, J(uniform) and the linear-class ceiling per seed; cached on disk, since the ceiling takes ~30 s."""
    cache = {}
    if os.path.exists(REFERENCE_CACHE):
        with open(REFERENCE_CACHE) as f:
            cache = json.load(f)
    keys = {seed: f"N={n_agents},S={n_states},seed={seed}" + (",realisable" if realisable else "") for seed in seeds}
    todo = [seed for seed in seeds if keys[seed] not in cache]
    if todo:
        with ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn")) as pool:
            computed = list(
                pool.map(_reference, todo, [n_agents] * len(todo), [n_states] * len(todo), [realisable] * len(todo))
            )
        for seed, ref in zip(todo, computed, strict=True):
            cache[keys[seed]] = ref
        os.makedirs(os.path.dirname(REFERENCE_CACHE), exist_ok=True)
        with open(REFERENCE_CACHE, "w") as f:
            json.dump(cache, f, indent=2)
    return {seed: cache[keys[seed]] for seed in seeds}


def _reference(seed: int, n_agents: int, n_states: int, realisable: bool = False) -> dict:
    th.set_num_threads(1)
    env = random_mdp.parallel_env(n_agents=n_agents, n_states=n_states, seed=seed, realisable=realisable)
    ceiling, _ = mdp_exact.boltzmann_policy_ceiling(env, steps=1500, lr=0.1, restarts=3, seed=seed)
    return {
        "J_star": mdp_exact.optimal_average_reward(env),
        "J_uniform": mdp_exact.average_reward(env, mdp_exact.uniform_policies(env)),
        "J_ceiling": ceiling,
    }


def run_all(runs: list[Run], jobs: int) -> list[dict]:
    with ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn")) as pool:
        return list(pool.map(one_run, runs))


def summarise(records: list[dict], refs: dict[int, dict]) -> list[dict]:
    """Per-variant medians of J, the share of the gap from J(uniform) to the ceiling closed, and Deco/Central."""
    for r in records:
        ref = refs[r["seed"]]
        r.update(ref)
        r["gain"] = r["J"] - ref["J_uniform"]
        r["gap_closed"] = r["gain"] / (ref["J_ceiling"] - ref["J_uniform"])
    rows = []
    for name in VARIANTS:
        mine = [r for r in records if r["variant"] == name]
        if not mine:
            continue
        row = {
            "variant": name,
            "J_median": float(np.median([r["J"] for r in mine])),
            "gain_median": float(np.median([r["gain"] for r in mine])),
            "gap_closed_median": float(np.median([r["gap_closed"] for r in mine])),
            "gap_closed_min": float(np.min([r["gap_closed"] for r in mine])),
            "value_mae_median": float(np.median([r["values"]["mae"] for r in mine])),
            "value_scale_median": float(np.median([r["values"]["exact_scale"] for r in mine])),
        }
        r2 = [r["values"].get("estimator_r2_on_policy") for r in mine]
        if all(v is not None for v in r2):
            row["estimator_r2_median"] = float(np.median(r2))
        if variant_family(name) == "Deco":
            central = {r["seed"]: r for r in records if r["variant"] == name[0] + "-Central"}
            key = "truncated_learned_mean_over_agents" if name == "Q-Deco" else "learned_mean_over_agents"
            gaps = [
                np.abs(np.array(r["values"]["learned_mean_over_agents"]) - np.array(central[r["seed"]]["values"][key]))
                for r in mine
                if r["seed"] in central and central[r["seed"]]["values"].get(key) is not None
            ]
            if gaps:
                row["value_mae_vs_central_median"] = float(np.median([g.mean() for g in gaps]))
            ratios = [r["gain"] / central[r["seed"]]["gain"] for r in mine if r["seed"] in central]
            if ratios:
                gains = [central[r["seed"]]["gain"] for r in mine if r["seed"] in central]
                row["deco_over_central_median"] = float(np.median(ratios))
                row["deco_over_central_of_means"] = float(np.mean([r["gain"] for r in mine]) / np.mean(gains))
        rows.append(row)
    return rows


def print_table(rows: list[dict], refs: dict[int, dict], title: str) -> None:
    print()
    print(title)
    ju = np.median([r["J_uniform"] for r in refs.values()])
    jc = np.median([r["J_ceiling"] for r in refs.values()])
    js = np.median([r["J_star"] for r in refs.values()])
    print(f"medians over seeds: J(uniform) {ju:.4f}, linear-class ceiling {jc:.4f}, J* {js:.4f}")
    print(f"{'variant':<13}{'J':>9}{'gain':>9}{'gap closed':>12}{'(min)':>8}{'Deco/Central':>14}{'value MAE':>11}")
    for row in rows:
        ratio = row.get("deco_over_central_median")
        central = next((r for r in rows if r["variant"] == row["variant"][0] + "-Central"), None)
        ratio_s = "" if ratio is None else f"{ratio:.3f}"
        if ratio is not None and central is not None and central["gap_closed_median"] < 0.02:
            ratio_s = "(Central ~0)"  # a ratio to a gain near zero says nothing
        print(
            f"{row['variant']:<13}{row['J_median']:>9.4f}{row['gain_median']:>+9.4f}{row['gap_closed_median']:>12.3f}"
            f"{row['gap_closed_min']:>8.3f}{ratio_s:>14}{row['value_mae_median']:>11.3f}"
        )


def plot_curves(records: list[dict], refs: dict[int, dict], family: str, path: str, title: str) -> None:
    seed = min(r["seed"] for r in records)
    ref = refs[seed]
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.6))
    colours = {"Deco": "tab:blue", "Central": "tab:green", "Decentral": "tab:orange", "Independent": "tab:red"}
    for r in records:
        if not r["variant"].startswith(family) or r["seed"] != seed:
            continue
        c = "tab:purple" if r["variant"] == "Q-Deco-joint" else colours[variant_family(r["variant"])]
        axes[0].plot(r["curve"]["t"], r["curve"]["running_average"], color=c, lw=1.8, label=r["variant"])
        axes[0].plot(r["curve"]["t"][::5], r["curve"]["J"][::5], "o", color=c, ms=3.5)
    for value, name, ls in (
        (ref["J_star"], "J*", "--"),
        (ref["J_ceiling"], "linear-class ceiling", "-."),
        (ref["J_uniform"], "J(uniform)", ":"),
    ):
        axes[0].axhline(value, color="k", ls=ls, lw=1, label=f"{name} {value:.3f}")
    axes[0].set_title(f"seed {seed}: running average of r̄ (lines), exact J(π_t) (dots)")
    axes[0].set_xlabel("iteration t")
    axes[0].set_ylabel("globally averaged return")
    axes[0].legend(fontsize=8)
    for name in (v for v in VARIANTS if v.startswith(family)):
        mine = [r for r in records if r["variant"] == name]
        if not mine:
            continue
        t = np.array(mine[0]["curve"]["t"])
        closed = np.array(
            [
                (np.array(r["curve"]["J"]) - refs[r["seed"]]["J_uniform"])
                / (refs[r["seed"]]["J_ceiling"] - refs[r["seed"]]["J_uniform"])
                for r in mine
            ]
        )
        c = "tab:purple" if name == "Q-Deco-joint" else colours[variant_family(name)]
        axes[1].plot(t, closed.mean(axis=0), color=c, lw=2, label=f"{name} ({len(mine)} seeds)")
        axes[1].fill_between(t, closed.min(axis=0), closed.max(axis=0), color=c, alpha=0.15)
    axes[1].axhline(1.0, color="k", ls="-.", lw=1, label="linear-class ceiling")
    axes[1].axhline(0.0, color="k", ls=":", lw=1, label="uniform")
    axes[1].set_title("gap J(uniform) → ceiling closed by J(π_t): mean, min–max over seeds")
    axes[1].set_xlabel("iteration t")
    axes[1].legend(fontsize=8)
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_values(records: list[dict], family: str, path: str, title: str) -> None:
    seed = min(r["seed"] for r in records)
    mine = [r for r in records if r["variant"].startswith(family) and r["seed"] == seed]
    fig, axes = plt.subplots(1, len(mine), figsize=(5 * len(mine), 4.2))
    for ax, r in zip(np.atleast_1d(axes), mine, strict=True):
        v = r["values"]
        if "samples" in v:  # a joint Q on 10 x 1024 entries: scatter a sample of states and joint actions
            ax.scatter(v["samples"]["exact"], v["samples"]["learned"], s=6, alpha=0.5)
            lim = [min(v["samples"]["exact"]), max(v["samples"]["exact"])]
            ax.plot(lim, lim, "k--", lw=1)
            ax.set_xlabel("exact joint Q(s, a), centred")
            ax.set_ylabel("learned (agent 0), centred")
        else:
            learned, exact = np.array(v["learned_mean_over_agents"]), np.array(v["exact_mean_over_agents"])
            x = np.arange(learned.size)
            ax.bar(x - 0.2, exact.ravel(), 0.4, label="exact")
            ax.bar(x + 0.2, learned.ravel(), 0.4, label="learned (mean over agents)")
            ax.set_xlabel("state" if learned.ndim == 1 else "(state, own action), flattened")
            ax.legend(fontsize=8)
        ax.set_title(f"{r['variant']}: {v['kind']} at t={r['values_at']}, MAE {v['mae']:.3f}", fontsize=9)
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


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
    parser.add_argument("--realisable", action="store_true", help="the instance whose r̄ is linear in φ")
    parser.add_argument("--mu-source", choices=["reward", "estimate"], default="reward", help="μ on r^i or on r̂")
    parser.add_argument("--actor-warmup", type=int, default=0, help="iterations before the actor moves")
    parser.add_argument("--estimator-step", choices=["sgd", "nlms"], default="sgd", help="LMS or normalised LMS")
    parser.add_argument(
        "--own-features", choices=["policy", "tabular"], default="policy", help="the features of V-Deco's ζ"
    )
    parser.add_argument(
        "--ablation", action="store_true", help="the issue-13 grid of options (6k iterations, the tuned scales)"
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
        with open(os.path.join(args.out, "results.json"), "w") as f:
            json.dump({"setting": args.setting, **setting, "references": refs, "summary": rows, "runs": records}, f)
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


def variant_family(name: str) -> str:
    """:return: ``"Deco"``, ``"Central"``, ``"Decentral"`` or ``"Independent"`` (``"Q-Deco-joint"`` is a Deco)"""
    return name.split("-")[1]


#: Variants that run only some ablation configs.
ABLATION_ONLY = {"Q-Deco-joint": ("paper", RECOMMENDED)}


def uses_estimator(name: str) -> bool:
    """Whether a variant fits ``λ`` or ``ζ`` (what the NLMS option changes)."""
    algo = VARIANTS[name]
    return bool(algo.uses_reward_estimator or getattr(algo, "uses_truncated_estimator", False))


def effective_options(name: str, config: dict) -> dict:
    """The part of an ablation config that changes variant ``name`` (see :data:`ABLATION_CONFIGS`)."""
    algo = VARIANTS[name]
    kind = variant_family(name)
    out = {}
    if "mu_source" in config and algo.reward_source == "estimate":
        out["mu_source"] = config["mu_source"]
    if "estimator_step" in config and uses_estimator(name) and kind in ("Deco", "Decentral"):
        out["estimator_step"] = config["estimator_step"]
    if "actor_warmup_steps" in config and kind in ("Deco", "Central"):
        out["actor_warmup_steps"] = config["actor_warmup_steps"]
    return out


def ablation(args: argparse.Namespace) -> None:
    """
    The issue-13 grid on one instance: every variant under the paper's listing, each option alone, the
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


def save_ablation(
    path: str, instance: str, iterations: int, refs: dict, records: list, table: list | None = None
) -> None:
    slim = [{k: v for k, v in r.items() if k != "policies"} | {"policies": r["policies"]} for r in records]
    with open(path + ".tmp", "w") as f:
        json.dump({"instance": instance, "iterations": iterations, "references": refs, "table": table, "runs": slim}, f)
    os.replace(path + ".tmp", path)


def ablation_table(records: list[dict], refs: dict[int, dict]) -> list[dict]:
    """One row per (config, variant): gap closed per seed, R² at the end, and Deco/Central per seed."""
    for r in records:
        ref = refs[r["seed"]]
        r["gain"] = r["J"] - ref["J_uniform"]
        r["gap_closed"] = r["gain"] / (ref["J_ceiling"] - ref["J_uniform"])

    def find(name: str, seed: int, opts: dict) -> dict:
        key = tuple(sorted(opts.items()))
        return next(
            r for r in records if (r["variant"], r["seed"], tuple(sorted(r["options"].items()))) == (name, seed, key)
        )

    seeds = sorted({r["seed"] for r in records})
    rows = []
    for config_name, config in ABLATION_CONFIGS.items():
        for name in VARIANTS:
            opts = effective_options(name, config)
            if (config and not opts) or config_name not in ABLATION_ONLY.get(name, ABLATION_CONFIGS):
                continue
            mine = [find(name, seed, opts) for seed in seeds]
            row = {
                "config": config_name,
                "variant": name,
                "options": opts,
                "gap_closed": [r["gap_closed"] for r in mine],
                "gap_closed_median": float(np.median([r["gap_closed"] for r in mine])),
            }
            r2 = [r["curve"]["estimator_r2"][-1] for r in mine]
            if all(v is not None for v in r2):
                row["estimator_r2_final"] = r2
                row["estimator_r2_median"] = float(np.median(r2))
            if variant_family(name) == "Deco":
                central = name[0] + "-Central"
                gains = [find(central, seed, effective_options(central, config))["gain"] for seed in seeds]
                # A Central that has not moved (e.g. still in its warm-up) gives no ratio.
                ratios = [r["gain"] / g if abs(g) > 1e-12 else float("nan") for r, g in zip(mine, gains, strict=True)]
                row["deco_over_central"] = ratios
                row["deco_over_central_median"] = float(np.median(ratios))
                row["deco_over_central_of_means"] = float(np.mean([r["gain"] for r in mine]) / np.mean(gains))
            rows.append(row)
    return rows


def print_ablation(table: list[dict], instance: str, iterations: int, seeds: list[int]) -> None:
    print(f"\nablation, {instance} instance, {iterations} iterations, seeds {seeds}: gap closed to the linear ceiling")
    print(
        f"{'config':<13}{'variant':<15}{'median':>8}{'per seed':>36}{'R²':>7}{'Deco/Central (of means; per seed)':>44}"
    )
    for row in table:
        per_seed = " ".join(f"{v:+.2f}" for v in row["gap_closed"])
        r2 = f"{row['estimator_r2_median']:.2f}" if "estimator_r2_median" in row else ""
        ratio = ""
        if "deco_over_central" in row:
            per = " ".join(f"{v:+.2f}" for v in row["deco_over_central"])
            ratio = f"{row['deco_over_central_of_means']:+.2f}; {per}"
        print(
            f"{row['config']:<13}{row['variant']:<15}{row['gap_closed_median']:>+8.3f}{per_seed:>36}{r2:>7}{ratio:>44}"
        )


def plot_ablation(records: list[dict], refs: dict[int, dict], table: list[dict], path: str, instance: str) -> None:
    """Left: median gap closed per config and variant. Right: the Deco estimators' on-policy R² over time."""
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(14, 4.8))
    configs = list(ABLATION_CONFIGS)
    names = list(VARIANTS)
    width = 0.8 / len(configs)
    for k, config in enumerate(configs):
        values = [
            next((r["gap_closed_median"] for r in table if r["config"] == config and r["variant"] == n), np.nan)
            for n in names
        ]
        ax.bar(np.arange(len(names)) + (k - len(configs) / 2 + 0.5) * width, values, width, label=config)
    ax.set_xticks(np.arange(len(names)), names, rotation=20, fontsize=8)
    ax.axhline(0, color="k", lw=0.8)
    ax.set_ylabel("median gap closed (uniform → linear ceiling)")
    ax.set_title(f"{instance} instance: each option alone and together")
    ax.legend(fontsize=7, ncol=2)
    for config, style in (("paper", ":"), ("NLMS", "--"), (RECOMMENDED, "-")):
        for name, colour in (("Q-Deco", "tab:blue"), ("V-Deco", "tab:purple")):
            opts = tuple(sorted(effective_options(name, ABLATION_CONFIGS[config]).items()))
            mine = [r for r in records if r["variant"] == name and tuple(sorted(r["options"].items())) == opts]
            if not mine:
                continue
            curves = np.array([[np.nan if v is None else v for v in r["curve"]["estimator_r2"]] for r in mine])
            bx.plot(
                mine[0]["curve"]["t"], np.nanmedian(curves, axis=0), color=colour, ls=style, label=f"{name}, {config}"
            )
    bx.set_ylim(-2, 1.05)
    bx.axhline(1.0, color="k", lw=0.8)
    bx.set_xlabel("iteration t")
    bx.set_ylabel("on-policy R² of R(s, a; λ^i) against r̄ (median over seeds)")
    bx.set_title("the estimator over time")
    bx.legend(fontsize=7)
    for a in (ax, bx):
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
