"""Train a networked team on MPE Cooperative Spread with private rewards; save, reload, evaluate and plot it.

This is the README's ``make demo``::

    python examples/train_spread.py                  # Q-Deco with the tuned defaults
    python examples/train_spread.py --algo vdeco     # V-Deco, same budget
    python examples/train_spread.py --preset paper   # the paper's 2x64 ReLU, actor lr 1e-4, critic lr 2e-4
    python examples/train_spread.py --no-consensus   # ablation: every estimator fits only its own reward
    python examples/train_spread.py --algo qcentral  # a comparison: qcentral, qdecentral, qindependent, v...
    python examples/train_spread.py --continuous     # Box(0, 1, (5,)) actions, as in the paper
    python examples/train_spread.py --continuous --reward-mode nearest --preset paper   # Sec. 5.2 as written
    python examples/train_spread.py --hyperparams docs/studies/data/tune_spread/qdeco.yml   # a tuned entry
    python examples/train_spread.py --estimator-form terms   # the reward estimate as a sum of per-agent terms
    python examples/train_spread.py --seed 1 --out results/demo/qdeco_seed1 --record results/demo/qdeco_seed1.json

Each agent sees only its own reward (``reward_mode="private"`` by default) and talks only to its two neighbours on
a ring. Training steps :class:`sb3_deco_envs.spread_vec.VectorSpread`, which equals mpe2 step by step (tested) and is
~20× faster; ``--env-backend mpe2`` steps mpe2 copies instead. The script evaluates the reloaded team on mpe2's own env,
with the uniform random policy (and, for Box actions, the stand-still policy) on the same 100 reset seeds (paired
comparisons), reports how well every agent's reward estimator ``R(s, a; λ^i)`` predicts the team reward ``r̄`` on
fresh steps, and writes ``summary_<tag>.json`` and ``learning_curve_<tag>.png`` to ``--out``. ``--record FILE``
also writes the run's record for the benchmarks page (:func:`write_record`): the summary with every setting, the
evaluation's reset seeds, the code version and the machine, the CPU time and the learning curve.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import os
import sys
import time
from dataclasses import dataclass

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import networkx as nx  # noqa: E402
import numpy as np  # noqa: E402
import torch as th  # noqa: E402
from torch import nn  # noqa: E402

import sb3_deco  # noqa: E402
from sb3_deco import DecoTeam  # noqa: E402
from sb3_deco.common.team.evaluation import EpisodeStats, random_policy, run_episodes, stand_still_policy  # noqa: E402
from sb3_deco_envs import spread  # noqa: E402
from sb3_deco_envs.spread_vec import VectorSpread  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from oracle_learners import QDecoOnTeamReward, VDecoOnTeamReward  # noqa: E402

ALGOS = {
    name.lower(): getattr(sb3_deco, name)
    for name in ("QDeco", "VDeco", "QCentral", "VCentral", "QDecentral", "VDecentral", "QIndependent", "VIndependent")
}
ALGOS["qcentral_peragent"] = sb3_deco.baselines.QCentralPerAgent


ALGOS["qdeco_oracle"] = QDecoOnTeamReward
ALGOS["vdeco_oracle"] = VDecoOnTeamReward
#: The entry of a ``--hyperparams`` file that an oracle reads: its Deco's, so that against Deco only the reward changes.
FILE_ENTRY = {"qdeco_oracle": "qdeco", "vdeco_oracle": "vdeco"}

#: Hyperparameters per preset. "tuned" was chosen by short runs on a 2-core machine (see NOTES.md).
PRESETS: dict[str, dict] = {
    "tuned": dict(
        n_steps=128,
        batch_size=256,
        n_epochs=4,
        learning_rate=3e-4,
        critic_learning_rate=1e-3,
        gamma=0.99,
        gae_lambda=0.95,
        ent_coef=0.01,
        estimator_learning_rate=0.1,
        estimator_epochs=8,
        estimator_kwargs={"architecture": "pooled"},
        # One SGD step of the estimator per round for 32 rounds, then 8 rounds that only mix.
        consensus_kwargs={"rounds": 40, "fit_blocks": 32},
    ),
}
# The library's own defaults (DecoTeam(algo, env, graph, n_envs=8) with nothing else set).
PRESETS["defaults"] = dict(consensus_kwargs={})
# The paper's Sec. 5.2 networks and learning rates, everything else as tuned.
PRESETS["paper"] = {
    **PRESETS["tuned"],
    "learning_rate": 1e-4,
    "critic_learning_rate": 2e-4,
    "policy_kwargs": dict(net_arch=[64, 64], activation_fn=nn.ReLU),
}


@dataclass
class Args:
    algo: str = "qdeco"
    """qdeco, vdeco, or a comparison: qcentral, vcentral, qdecentral, vdecentral, qindependent, vindependent"""
    preset: str = "tuned"
    """tuned, paper (the paper's learning rates and ReLU networks) or defaults (the library's defaults)"""
    timesteps: int = 400_000
    """joint env steps (one step of one env copy, all agents acting)"""
    n_envs: int = 8
    seed: int = 0
    n_agents: int = 4
    max_cycles: int = 30
    continuous: bool = False
    """Box(0, 1, (5,)) actions (the paper's setting) instead of Discrete(5)"""
    reward_mode: str = "private"
    """private (landmark i's coverage term), nearest (the paper's: own distance to the closest landmark, -1 per
    collision) or shared"""
    env_backend: str = "vector"
    """vector (sb3_deco_envs.spread_vec, equal to mpe2 and faster) or mpe2"""
    eval_episodes: int = 100
    eval_seed: int = 10_000
    """episode k of the evaluation is reset with eval_seed + k, for both policies"""
    deterministic: bool = False
    """evaluate the trained team with its policies' modes instead of sampling"""
    no_consensus: bool = False
    q_advantage: str = "auto"
    """Q variants: auto, critic (Eq. 5 as written) or return (the critic's TD(λ) target for Q(s, a^i))"""
    critic_architecture: str = "mlp"
    """Q variants: mlp, decomposed (a state value plus an own-action advantage head that starts flat) or compatible
    (Box: a state value plus an advantage linear in the action's standardised Gaussian noise)"""
    critic_epochs: int = 0
    """epochs per rollout that train only the critic, after the actor-critic epochs"""
    progress_bar: bool = False
    tensorboard_log: str | None = None
    threads: int = 1
    """torch threads; one is fastest for these small networks"""
    hyperparams: str | None = None
    """a YAML file as ``sb3-deco train --hyperparams`` reads it (``tune_spread.py`` writes one per learner): its
    entry for ``--algo`` replaces the preset's hyperparameters; its ``env_kwargs`` and ``n_envs`` must be the task's"""
    estimator_form: str = "joint"
    """Deco variants: joint (the paper's estimator of r̄) or terms (a sum of per-agent terms, each agent's fitted to
    its own reward, with the form's own step size and passes)"""
    out: str = "results/spread"
    record: str | None = None
    """also write the run's record (the summary, settings, reset seeds, code, machine, CPU time, learning curve)"""


CHOICES = {
    "algo": list(ALGOS),
    "preset": list(PRESETS),
    "reward_mode": list(spread.REWARD_MODES),
    "env_backend": ["vector", "mpe2"],
    "q_advantage": ["auto", "critic", "return", "estimate"],
    "critic_architecture": ["mlp", "decomposed", "compatible"],
    "estimator_form": ["joint", "terms"],
}


def parse_args() -> Args:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in dataclasses.fields(Args):
        flag = "--" + f.name.replace("_", "-")
        if f.type in ("bool", bool):
            parser.add_argument(flag, action="store_true", default=f.default)
        elif f.name in CHOICES:
            parser.add_argument(flag, choices=CHOICES[f.name], default=f.default)
        else:
            kind = int if f.type in ("int", int) else str
            parser.add_argument(flag, type=kind, default=f.default)
    return Args(**vars(parser.parse_args()))


def paired(trained: np.ndarray, baseline: np.ndarray) -> dict[str, float]:
    diff = trained - baseline
    return {"mean_diff": float(diff.mean()), "se_diff": float(diff.std(ddof=1) / np.sqrt(len(diff)))}


def learning_curve(monitor: str, random_mean: float, final: float, title: str, path: str) -> None:
    rows = np.loadtxt(monitor, delimiter=",", skiprows=2, ndmin=2)
    returns, lengths = rows[:, 0], rows[:, 1]
    # Episodes of all env copies, in the order they ended; x is the joint env steps they account for.
    steps = np.cumsum(lengths)
    window = max(1, min(400, len(returns) // 10))
    kernel = np.ones(window) / window
    mean = np.convolve(returns, kernel, mode="valid")
    std = np.sqrt(np.maximum(np.convolve(returns**2, kernel, mode="valid") - mean**2, 0.0))
    x = steps[window - 1 :]
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(x, mean, color="tab:blue", lw=2, label=f"training episodes, running mean ({window})")
    ax.fill_between(x, mean - std, mean + std, color="tab:blue", alpha=0.15, label="± 1 std of episodes")
    ax.axhline(random_mean, color="tab:red", ls="--", label=f"uniform random policy ({random_mean:.1f})")
    ax.axhline(final, color="tab:green", ls=":", lw=2, label=f"reloaded team, evaluation ({final:.1f})")
    ax.set_xlabel("joint env steps")
    ax.set_ylabel("team return (sum over steps of mean reward)")
    ax.set_title(title)
    ax.legend(loc="lower right", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run_tag(args: Args) -> str:
    """:return: the suffix of this run's files: the algorithm, then the options that change it"""
    return (
        args.algo
        + ("" if args.preset == "tuned" else f"_{args.preset}")
        + ("_noconsensus" if args.no_consensus else "")
        + ("" if args.q_advantage == "auto" else f"_qadv-{args.q_advantage}")
        + ("" if args.critic_architecture == "mlp" else f"_critic-{args.critic_architecture}")
        + ("" if args.critic_epochs == 0 else f"_cep{args.critic_epochs}")
        + ("" if args.hyperparams is None else "_file")
        + ("" if args.estimator_form == "joint" else f"_{args.estimator_form}")
        + ("_continuous" if args.continuous else "")
        + ("" if args.reward_mode == "private" else f"_{args.reward_mode}")
    )


def episode_record(stats: EpisodeStats) -> dict:
    """:return: per-episode arrays as lists (for paired comparisons between runs on the same reset seeds)"""
    return {
        "returns": stats.returns.tolist(),
        "scores": stats.scores.tolist(),
        **{f"{k}_sum": v.tolist() for k, v in stats.info_sums.items()},
        **{f"{k}_final": v.tolist() for k, v in stats.info_final.items()},
    }


def file_hyperparams(args: Args) -> dict:
    """
    :return: ``args.algo``'s entry of the file ``args.hyperparams`` (an oracle's: its Deco's, :data:`FILE_ENTRY`),
        less its ``env_kwargs`` and ``n_envs``
    :raises ValueError: where the file has no such entry, or its task is not this run's (tuned on another task)
    """
    from sb3_deco.cli_setup import load_hyperparams

    assert args.hyperparams is not None
    entry = FILE_ENTRY.get(args.algo, args.algo)
    hyper = load_hyperparams("spread", entry, args.hyperparams)
    env_kwargs, n_envs = hyper.pop("env_kwargs", {}), hyper.pop("n_envs", args.n_envs)
    task = {"N": args.n_agents, "max_cycles": args.max_cycles}
    if n_envs != args.n_envs or any(env_kwargs.get(k, v) != v for k, v in task.items()):
        raise ValueError(
            f"{args.hyperparams}: its {entry} entry is for n_envs={n_envs}, env_kwargs={env_kwargs}; this run has "
            f"n_envs={args.n_envs}, {task}"
        )
    return hyper


def with_estimator_form(hyper: dict, form: str) -> dict:
    """:return: ``hyper`` with a reward estimator of ``form`` at that form's defaults (network, step size, passes):
    a tuned joint estimator's settings are not a terms estimator's, which fits another target with its own network"""
    joint_only = ("estimator_learning_rate", "estimator_epochs", "estimator_kwargs")
    out = {k: v for k, v in hyper.items() if k not in joint_only}
    out["estimator"] = {"form": form}
    return out


#: Bins of joint steps in a record's learning curve.
CURVE_BINS = 40


def binned_curve(monitor: str, timesteps: int, bins: int = CURVE_BINS) -> dict[str, list]:
    """:return: per equal bin of joint steps, the training episodes that ended in it and their mean team return"""
    rows = np.loadtxt(monitor, delimiter=",", skiprows=2, ndmin=2)
    ends = np.cumsum(rows[:, 1])
    which = np.minimum((ends * bins / timesteps).astype(int), bins - 1)
    counts = [int((which == b).sum()) for b in range(bins)]
    means = [float(rows[which == b, 0].mean()) if counts[b] else None for b in range(bins)]
    return {"bin_end_steps": [timesteps * (b + 1) // bins for b in range(bins)], "episodes": counts, "mean": means}


def write_record(args: Args, summary: dict, cpu_seconds: float, train_cpu_seconds: float, monitor: str) -> None:
    """
    Write ``args.record``: the run's summary with its settings (``args``), the reset seeds of its evaluation
    episodes (the same for the random policy, whose own seed is ``args.seed``), the code version and machine
    (``run_context.py``), its CPU time (the whole run, and ``learn`` alone) and its binned learning curve.
    """
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from run_context import run_context
    from study_records import write_json

    record = {
        **summary,
        "args": dataclasses.asdict(args),
        "eval_reset_seeds": [args.eval_seed + k for k in range(args.eval_episodes)],
        "random_policy_seed": args.seed,
        **run_context(),
        "cpu_seconds": cpu_seconds,
        "train_cpu_seconds": train_cpu_seconds,
        "curve": binned_curve(monitor, args.timesteps),
    }
    folder = os.path.dirname(args.record or "")
    if folder:
        os.makedirs(folder, exist_ok=True)
    write_json(str(args.record), record)


def main(args: Args) -> dict:
    cpu_start = time.process_time()
    th.set_num_threads(args.threads)
    algo = ALGOS[args.algo]
    os.makedirs(args.out, exist_ok=True)
    tag = run_tag(args)
    hyper = copy.deepcopy(PRESETS[args.preset]) if args.hyperparams is None else file_hyperparams(args)
    consensus_kwargs = hyper.pop("consensus_kwargs", None) or hyper.pop("consensus", {})
    if args.estimator_form != "joint":
        hyper = with_estimator_form(hyper, args.estimator_form)
    if args.q_advantage != "auto":
        hyper["q_advantage"] = args.q_advantage
    if args.critic_architecture != "mlp":
        hyper["policy_kwargs"] = {**hyper.get("policy_kwargs", {}), "critic_architecture": args.critic_architecture}
    if args.critic_epochs:
        hyper["critic_epochs"] = args.critic_epochs
    if args.no_consensus:
        consensus_kwargs["rounds"] = 0

    env_kwargs = dict(
        N=args.n_agents, max_cycles=args.max_cycles, reward_mode=args.reward_mode, continuous_actions=args.continuous
    )

    def make_env():
        return spread.parallel_env(**env_kwargs)

    train_env = VectorSpread(num_envs=args.n_envs, **env_kwargs) if args.env_backend == "vector" else make_env

    monitor_dir = os.path.join(args.out, f"monitor_{tag}")
    team = DecoTeam(
        algo,
        train_env,
        graph=nx.cycle_graph(args.n_agents),
        n_envs=args.n_envs,
        seed=args.seed,
        consensus=consensus_kwargs,
        verbose=1,
        tensorboard_log=args.tensorboard_log,
        config={"monitor_dir": monitor_dir},
        **hyper,
    )
    print(
        f"Training {algo.__name__} ({args.preset}) on Spread N={args.n_agents}, {args.reward_mode} rewards, "
        f"{'Box' if args.continuous else 'Discrete'} actions, ring graph, "
        f"{args.timesteps} joint steps over {args.n_envs} env copies"
    )
    start, train_cpu = time.time(), time.process_time()
    team.learn(total_timesteps=args.timesteps, log_interval=10, progress_bar=args.progress_bar)
    train_time, train_cpu = time.time() - start, time.process_time() - train_cpu

    model_dir = os.path.join(args.out, "models", tag)
    team.save(model_dir)
    team = DecoTeam.load(model_dir, env=make_env, algo_class=algo)
    print(f"Saved and reloaded {model_dir}")

    # Evaluation on mpe2's own env, whatever the training backend.
    env = make_env()
    stats = team.evaluate_episodes(args.eval_episodes, deterministic=args.deterministic, seed=args.eval_seed)
    rand_stats = run_episodes(env, random_policy(env, seed=args.seed), args.eval_episodes, seed=args.eval_seed)
    trained, rand = stats.returns, rand_stats.returns
    still = None
    if args.continuous:
        still = run_episodes(env, stand_still_policy(env), args.eval_episodes, seed=args.eval_seed).returns
    r2 = team.estimator_r2(n_steps=3000, seed=args.eval_seed) if algo.uses_reward_estimator else {}
    cmp = paired(trained, rand)
    summary = {
        "algorithm": algo.__name__,
        "preset": args.preset,
        "consensus": not args.no_consensus,
        "continuous_actions": args.continuous,
        "reward_mode": args.reward_mode,
        "env_backend": args.env_backend,
        "timesteps": args.timesteps,
        "n_envs": args.n_envs,
        "seed": args.seed,
        "train_seconds": train_time,
        "eval_episodes": args.eval_episodes,
        "deterministic_eval": args.deterministic,
        "trained_mean": float(trained.mean()),
        "trained_std": float(trained.std()),
        "random_mean": float(rand.mean()),
        "random_std": float(rand.std()),
        **cmp,
        "margin_over_3se": bool(cmp["mean_diff"] >= 2.0 and cmp["mean_diff"] > 3 * cmp["se_diff"]),
        "evaluation": stats.summary(),
        "random_evaluation": rand_stats.summary(),
        "episodes": episode_record(stats),
        "random_returns": rand.tolist(),
        "estimator_r2": r2,
        "hyperparameters": json.loads(json.dumps({**hyper, "consensus": consensus_kwargs}, default=str)),
        "estimator_form": args.estimator_form,
    }
    if still is not None:
        summary["stand_still_mean"] = float(still.mean())
        summary["stand_still_returns"] = still.tolist()
        summary.update({f"{k}_vs_stand_still": v for k, v in paired(trained, still).items()})
    with open(os.path.join(args.out, f"summary_{tag}.json"), "w") as f:
        json.dump(summary, f, indent=2)
    png = os.path.join(args.out, f"learning_curve_{tag}.png")
    learning_curve(
        os.path.join(monitor_dir, "team.monitor.csv"),
        summary["random_mean"],
        summary["trained_mean"],
        f"{algo.__name__} on Spread (N={args.n_agents}, {args.reward_mode} rewards)",
        png,
    )

    print()
    print(f"{'policy':<28} {'team return':>18}   ({args.eval_episodes} episodes, paired reset seeds)")
    print(f"{'uniform random':<28} {rand.mean():>9.2f} ± {rand.std():<6.2f}")
    print(f"{algo.__name__ + ' (reloaded)':<28} {trained.mean():>9.2f} ± {trained.std():<6.2f}")
    print(f"{'paired difference':<28} {cmp['mean_diff']:>+9.2f} ± {cmp['se_diff']:<6.2f} (standard error)")
    if still is not None:
        print(f"{'stand still (all-zero)':<28} {still.mean():>9.2f} ± {still.std():<6.2f}")
        print(
            f"{'difference to stand still':<28} {summary['mean_diff_vs_stand_still']:>+9.2f} ± "
            f"{summary['se_diff_vs_stand_still']:<6.2f} (standard error)"
        )
    ev = stats.summary()
    if "occupied_landmarks_final_mean" in ev:
        print(
            f"coverage score {ev['score_mean']:.2f}, landmarks occupied at the last step "
            f"{ev['occupied_landmarks_final_mean']:.2f}, collisions per episode {ev['collisions_sum_mean']:.2f}"
        )
    if r2:
        print("estimator R² vs team reward: " + ", ".join(f"{a} {v:.3f}" for a, v in r2.items()))
    print(f"training time {train_time:.0f} s; wrote {png} and summary_{tag}.json")
    if args.record:
        monitor = os.path.join(monitor_dir, "team.monitor.csv")
        write_record(args, summary, time.process_time() - cpu_start, train_cpu, monitor)
        print(f"wrote the run's record {args.record}")
    return summary


if __name__ == "__main__":
    main(parse_args())
