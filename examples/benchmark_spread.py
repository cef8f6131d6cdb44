"""Throughput on MPE Spread against the SB3 recipe users run today, measured in the same process.

    python examples/benchmark_spread.py                 # make bench: 3 alternated repeats, 13–26 min on 2 cores
    python examples/benchmark_spread.py --repeats 1 --budget 4096 --eval-episodes 4   # a smoke run

Learners, at equal settings (Spread N=4, T=30, ``--n-envs`` copies, ``n_steps`` 128, 10 epochs, minibatch 256
samples per agent, the same total of joint env steps):

- **recipe**: SB3 PPO with one shared policy over SuperSuit's ``pettingzoo_env_to_vec_env_v1`` +
  ``concat_vec_envs_v1`` (the PettingZoo SB3 tutorial), on mpe2's shared reward. Each of its minibatches holds
  ``256 × N`` agent-samples, so it takes as many gradient steps as one Deco agent;
- **Q-Deco**, **V-Deco** (private rewards, consensus on ``λ``), and **IPPO** (``VIndependent``: each agent PPO on
  its own private reward), all ``DecoTeam`` on mpe2 copies with the library's defaults (``torch_threads=1``);
- **Q-Deco, agent by agent**: Q-Deco with ``stack_agents=False``, each agent acting and updating on its own
  (:mod:`sb3_deco.common.agent.stacked_update` stacks them by default; the results are equal to rounding);
- **Q-Deco, batched env**: the same on :class:`sb3_deco_envs.spread_vec.VectorSpread`, which steps all copies at once;
- **2 env procs**: the recipe with SuperSuit's ``num_cpus=2`` and Q-Deco with ``env_workers=2``, the copies
  stepped in two worker processes;
- **recipe, one-pass step**: the recipe on :class:`sb3_deco_envs.spread.PrivateSpread` with ``reward_mode="shared"``
  (mpe2's rewards), whose ``fast_step`` steps mpe2 in one pass as the Deco learners' copies do: the recipe with the same
  env stepping, to separate what the learners cost from what the env costs;
- **the paper's setting** (Sec. 5.2: Box actions, nearest-landmark rewards): Q-Deco, V-Deco and IPPO with
  ``continuous_actions=True`` and ``reward_mode="nearest"``; the recipe with Box actions on mpe2 (SB3's clipped
  Gaussian), and on the same one-pass step as the learners.

Columns: agent-steps/s of the whole ``learn`` (joint steps × N), of collection alone (the rollout loop: acting,
stepping, storing; a team's per-rollout estimator fits and consensus rounds count as learning), its ratio to the
raw mpe2 env with random actions (the ceiling), the ratio to the recipe (Discrete or Box, as the row's actions),
the ratio to the recipe on the same env step (the one-pass step; none for the batched env), the gradient steps
taken per agent, and
the team return ``Σ_t r̄_t`` (mpe2's mean reward) after the budget, mean over ``--eval-episodes`` seeded episodes.
The recipe runs with torch's own thread count, as a new user runs it. Every figure is a median over the repeats;
the learners run in a rotated order in each repeat, so drifts in machine load hit them alike. Writes
``DIR/benchmark.json`` and ``DIR/benchmark.png``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import networkx as nx  # noqa: E402
import numpy as np  # noqa: E402
import torch as th  # noqa: E402

from sb3_deco import DecoTeam, QDeco, VDeco, VIndependent  # noqa: E402
from sb3_deco.common.team.evaluation import run_episodes  # noqa: E402
from sb3_deco_envs import spread  # noqa: E402
from sb3_deco_envs.spread_vec import VectorSpread  # noqa: E402

N_AGENTS, MAX_CYCLES, N_STEPS, EPOCHS, BATCH_PER_AGENT = 4, 30, 128, 10, 256
LEARNERS = (
    "recipe",
    "Q-Deco",
    "V-Deco",
    "IPPO",
    "Q-Deco, agent by agent",
    "Q-Deco, batched env",
    "recipe, 2 env procs",
    "Q-Deco, 2 env procs",
    "recipe, one-pass step",
    "recipe, Box",
    "recipe, Box, one-pass step",
    "Q-Deco, Box",
    "V-Deco, Box",
    "IPPO, Box",
)
#: Each row's baselines: the plain recipe with the same kind of actions, and the recipe on the same env step.
BASELINES: dict[str, tuple[str, str | None]] = {
    name: ("recipe, Box", "recipe, Box, one-pass step") for name in LEARNERS if "Box" in name
}
BASELINES.update(
    {name: ("recipe", "recipe, one-pass step") for name in LEARNERS if "Box" not in name and "batched" not in name}
)
BASELINES["Q-Deco, batched env"] = ("recipe", None)


@dataclass
class Args:
    budget: int = 16_384
    """joint env steps per learner and repeat"""
    repeats: int = 3
    n_envs: int = 8
    eval_episodes: int = 20
    out: str = "results/benchmark"
    learners: list[str] | None = None
    """a subset of LEARNERS (the recipe always runs); all by default"""


class Timer:
    """Wraps a bound method and sums the wall time of its calls."""

    def __init__(self, obj: Any, name: str):
        self.seconds = 0.0
        inner = getattr(obj, name)

        def timed(*args: Any, **kwargs: Any) -> Any:
            start = time.perf_counter()
            try:
                return inner(*args, **kwargs)
            finally:
                self.seconds += time.perf_counter() - start

        setattr(obj, name, timed)


def make_env(**kwargs: Any) -> spread.PrivateSpread:
    return spread.parallel_env(N=N_AGENTS, max_cycles=MAX_CYCLES, reward_mode="private", **kwargs)


def make_box_env(**kwargs: Any) -> spread.PrivateSpread:
    """The paper's setting: Box actions, each agent's reward its distance to the nearest landmark (and collisions)."""
    return spread.parallel_env(
        N=N_AGENTS, max_cycles=MAX_CYCLES, reward_mode="nearest", continuous_actions=True, **kwargs
    )


def raw_agent_steps_per_second(joint_steps: int, seed: int) -> float:
    """mpe2's own ParallelEnv with uniform random actions: the ceiling of any collection loop on it."""
    env = spread.mpe_spread.parallel_env(N=N_AGENTS, max_cycles=MAX_CYCLES)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    start = time.perf_counter()
    for _ in range(joint_steps):
        _, _, terms, truncs, _ = env.step({a: int(rng.integers(5)) for a in env.possible_agents})
        if any(terms.values()) or any(truncs.values()):
            env.reset()
    return joint_steps * N_AGENTS / (time.perf_counter() - start)


def run_recipe(args: Args, seed: int, num_cpus: int = 1, one_pass: bool = False, box: bool = False) -> dict:
    """The PettingZoo SB3 tutorial: one PPO over SuperSuit's vectorised agents, shared reward."""
    import supersuit as ss
    from stable_baselines3 import PPO

    env: Any = spread.mpe_spread.parallel_env(N=N_AGENTS, max_cycles=MAX_CYCLES, continuous_actions=box)
    if one_pass:
        env = spread.parallel_env(N=N_AGENTS, max_cycles=MAX_CYCLES, reward_mode="shared", continuous_actions=box)
    vec = ss.pettingzoo_env_to_vec_env_v1(env)
    vec = ss.concat_vec_envs_v1(vec, args.n_envs, num_cpus=num_cpus, base_class="stable_baselines3")
    th.manual_seed(seed)  # PPO(seed=...) calls env.seed(), which SuperSuit's ConcatVecEnv lacks
    model = PPO("MlpPolicy", vec, n_steps=N_STEPS, batch_size=BATCH_PER_AGENT * N_AGENTS, n_epochs=EPOCHS)
    collect = Timer(model, "collect_rollouts")
    start = time.perf_counter()
    model.learn(args.budget * N_AGENTS)
    seconds = time.perf_counter() - start
    vec.close()
    act = lambda obs: {a: model.predict(o, deterministic=True)[0] for a, o in obs.items()}  # noqa: E731
    rollouts = model.num_timesteps // (N_STEPS * args.n_envs * N_AGENTS)
    minibatches = -(-N_STEPS * args.n_envs * N_AGENTS // (BATCH_PER_AGENT * N_AGENTS))
    evaluation_env = make_box_env if box else make_env
    return _row(
        args, model.num_timesteps, seconds, collect.seconds, 0.0, rollouts * EPOCHS * minibatches, act, evaluation_env
    )


def run_team(
    args: Args,
    algo: type,
    seed: int,
    batched: bool = False,
    workers: int = 0,
    stack_agents: bool = True,
    box: bool = False,
) -> dict:
    evaluation_env = make_box_env if box else make_env
    env: Any = VectorSpread(num_envs=args.n_envs, N=N_AGENTS, max_cycles=MAX_CYCLES) if batched else evaluation_env
    team = DecoTeam(
        algo,
        env,
        nx.cycle_graph(N_AGENTS),
        n_envs=args.n_envs,
        seed=seed,
        n_steps=N_STEPS,
        n_epochs=EPOCHS,
        batch_size=BATCH_PER_AGENT,
        config={"env_workers": workers, "stack_agents": stack_agents},
    )
    # Collection is the rollout loop; the per-rollout estimator fits and consensus rounds at its end are learning.
    collect, fits = Timer(team.loop, "collect_rollout"), Timer(team.loop, "end_rollout")
    start = time.perf_counter()
    team.learn(args.budget)
    seconds = time.perf_counter() - start
    team.close()
    act = lambda obs: team.predict(obs, deterministic=True)[0]  # noqa: E731
    rollouts = team.num_timesteps // (N_STEPS * args.n_envs)
    minibatches = -(-N_STEPS * args.n_envs // BATCH_PER_AGENT)
    steps = team.num_timesteps * N_AGENTS
    obstacle = team.loop.stacking_obstacle if team.stack_agents else "stack_agents=False"
    row = _row(
        args,
        steps,
        seconds,
        collect.seconds - fits.seconds,
        fits.seconds,
        rollouts * EPOCHS * minibatches,
        act,
        evaluation_env,
    )
    return {**row, "stacking_obstacle": obstacle}


def _row(
    args: Args,
    agent_steps: int,
    seconds: float,
    collect: float,
    fits: float,
    grad_steps: int,
    act: Callable,
    evaluation_env: Callable[[], Any],
) -> dict:
    stats = run_episodes(evaluation_env(), act, args.eval_episodes, seed=10_000)
    return {
        "agent_steps": agent_steps,
        "learn_agent_steps_per_s": agent_steps / seconds,
        "collect_agent_steps_per_s": agent_steps / collect,
        "seconds": seconds,
        "collect_seconds": collect,
        "estimator_and_consensus_seconds": fits,
        "gradient_steps_per_agent": grad_steps,
        "team_return": float(np.mean(stats.returns)),
    }


def main(args: Args) -> dict:
    runners: dict[str, Callable[[int], dict]] = {
        "recipe": lambda seed: run_recipe(args, seed),
        "Q-Deco": lambda seed: run_team(args, QDeco, seed),
        "V-Deco": lambda seed: run_team(args, VDeco, seed),
        "IPPO": lambda seed: run_team(args, VIndependent, seed),
        "Q-Deco, agent by agent": lambda seed: run_team(args, QDeco, seed, stack_agents=False),
        "Q-Deco, batched env": lambda seed: run_team(args, QDeco, seed, batched=True),
        "recipe, 2 env procs": lambda seed: run_recipe(args, seed, num_cpus=2),
        "Q-Deco, 2 env procs": lambda seed: run_team(args, QDeco, seed, workers=2),
        "recipe, one-pass step": lambda seed: run_recipe(args, seed, one_pass=True),
        "recipe, Box": lambda seed: run_recipe(args, seed, box=True),
        "recipe, Box, one-pass step": lambda seed: run_recipe(args, seed, one_pass=True, box=True),
        "Q-Deco, Box": lambda seed: run_team(args, QDeco, seed, box=True),
        "V-Deco, Box": lambda seed: run_team(args, VDeco, seed, box=True),
        "IPPO, Box": lambda seed: run_team(args, VIndependent, seed, box=True),
    }
    chosen = set(args.learners or LEARNERS)
    for name in list(chosen):
        chosen.update(b for b in BASELINES.get(name, ()) if b is not None)  # every row's baselines run too
    learners = [name for name in LEARNERS if name in chosen]
    runs: dict[str, list[dict]] = {name: [] for name in learners}
    raw: list[float] = []
    for r in range(args.repeats):
        order = learners[r % len(learners) :] + learners[: r % len(learners)]
        raw.append(raw_agent_steps_per_second(min(args.budget, 20_000), r))
        for name in order:
            runs[name].append(runners[name](r))
            print(f"repeat {r}: {name:<20} {runs[name][-1]['learn_agent_steps_per_s']:>8.0f} agent-steps/s", flush=True)
    raw_median = float(np.median(raw))
    summary: dict[str, dict] = {}
    for name in learners:
        med: dict[str, Any] = {
            k: float(np.median([run[k] for run in runs[name]])) for k in runs[name][0] if k != "stacking_obstacle"
        }
        med["stacking_obstacle"] = runs[name][-1].get("stacking_obstacle")
        # Ratios per repeat (each against the baseline of the same repeat), then their median.
        plain, same_step = BASELINES.get(name, (name, name))
        for key, baseline in (("ratio_to_recipe", plain), ("ratio_to_same_step_recipe", same_step)):
            pairs = zip(runs[name], runs[baseline], strict=True) if baseline is not None else []
            ratios = [a["learn_agent_steps_per_s"] / b["learn_agent_steps_per_s"] for a, b in pairs]
            med[key] = float(np.median(ratios)) if ratios else None
        med["collect_ratio_to_raw"] = med["collect_agent_steps_per_s"] / raw_median
        summary[name] = med
    threads = th.get_num_threads()
    print(f"\nSpread N={N_AGENTS}, {args.budget} joint steps, {args.n_envs} copies, medians of {args.repeats} repeats")
    print(f"raw mpe2, random actions: {raw_median:.0f} agent-steps/s; torch threads outside DecoTeam.learn: {threads}")
    print(
        f"{'learner':<27}{'learn/s':>9}{'× recipe':>10}{'× same step':>13}{'collect/s':>11}{'× raw':>7}"
        f"{'grad steps':>12}{'return':>9}  stacking"
    )
    for name, row in summary.items():
        same = "" if row["ratio_to_same_step_recipe"] is None else f"{row['ratio_to_same_step_recipe']:.2f}"
        print(
            f"{name:<27}{row['learn_agent_steps_per_s']:>9.0f}{row['ratio_to_recipe']:>10.2f}{same:>13}"
            f"{row['collect_agent_steps_per_s']:>11.0f}{row['collect_ratio_to_raw']:>7.2f}"
            f"{row['gradient_steps_per_agent']:>12.0f}{row['team_return']:>9.2f}  "
            f"{'' if 'recipe' in name else (row['stacking_obstacle'] or 'stacked')}"
        )
    os.makedirs(args.out, exist_ok=True)
    result = {"args": asdict(args), "raw_agent_steps_per_s": raw, "summary": summary, "runs": runs, "threads": threads}
    with open(os.path.join(args.out, "benchmark.json"), "w") as f:
        json.dump(result, f, indent=2)
    plot(summary, raw_median, os.path.join(args.out, "benchmark.png"), args)
    print(f"wrote benchmark.json and benchmark.png to {args.out}")
    return result


def plot(summary: dict[str, dict], raw: float, path: str, args: Args) -> None:
    names = list(summary)
    x = np.arange(len(names))
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(15, 5.2))
    ax.bar(x - 0.2, [summary[n]["learn_agent_steps_per_s"] for n in names], 0.4, label="whole learn")
    ax.bar(x + 0.2, [summary[n]["collect_agent_steps_per_s"] for n in names], 0.4, label="collection alone")
    ax.axhline(raw, color="k", ls="--", lw=1, label="raw mpe2, random actions")
    ax.axhline(0.7 * raw, color="k", ls=":", lw=1, label="70 % of raw")
    ax.set_xticks(x, names, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("agent-steps / s (median)")
    ax.legend(fontsize=8)
    ax.set_title(f"throughput, {args.budget} joint steps, {args.n_envs} copies")
    bx.bar(x, [summary[n]["team_return"] for n in names], color="tab:green")
    bx.set_xticks(x, names, rotation=30, ha="right", fontsize=8)
    bx.set_ylabel("team return Σ r̄ (higher is better)")
    bx.set_title(f"after the budget ({args.eval_episodes} episodes)")
    for a in (ax, bx):
        a.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--budget", type=int, default=Args.budget)
    parser.add_argument("--repeats", type=int, default=Args.repeats)
    parser.add_argument("--n-envs", type=int, default=Args.n_envs)
    parser.add_argument("--eval-episodes", type=int, default=Args.eval_episodes)
    parser.add_argument("--out", default=Args.out)
    parser.add_argument(
        "--learners", nargs="+", choices=LEARNERS, metavar="NAME", help=f"a subset of {LEARNERS} (with their baselines)"
    )
    main(Args(**vars(parser.parse_args())))
