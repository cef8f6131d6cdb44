"""The runs of the random networked MDP study (``linear_random_mdp.py``): the variants, settings and option grids,
one run of one variant on one seed through the batched linear path, and the exact references (J*, J(uniform) and the
linear policy class's ceiling) that the report compares with."""

from __future__ import annotations

import json
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context

import numpy as np
import torch as th

from sb3_deco import (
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
from sb3_deco.common.schedules import StepDecay
from sb3_deco.contrib.linear.batched_team import BatchedLinearTeam, squared_error_rate
from sb3_deco_envs import random_mdp
from sb3_deco_envs import random_mdp_exact as mdp_exact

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
    # The tuned scales on the realisable instance, with the recommended options, at the ablation's horizon.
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
    """The ablation's options (ABLATION_CONFIGS) of the team that differ from the paper's listing."""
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

    start, cpu = time.time(), time.process_time()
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
        "cpu_seconds": time.process_time() - cpu,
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
