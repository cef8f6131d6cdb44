"""Bare stepping of Spread, no learner: mpe2 copies against the batched ``VectorSpread``.

    python examples/env_speed.py --out results/env_speed                  # the benchmarks page's record, ~2 min
    python examples/env_speed.py --steps 20 --repeats 2 --out /tmp/speed   # a smoke run

``--copies`` copies of Spread (N = 4, private rewards, 30-step episodes) take the same uniform random actions,
``--steps`` joint steps per measurement, stepped four ways:

- **team, mpe2 copies**: ``JointVecEnv`` over :class:`sb3_deco_envs.spread.PrivateSpread` copies (one-pass step),
  as a team steps them: actions split per copy, observations stacked, state rows, rewards, auto-reset;
- **team, VectorSpread**: ``BatchedJointEnv`` over :class:`sb3_deco_envs.spread_vec.VectorSpread`, the same work on
  arrays;
- **env only, mpe2 copies**: each copy's own ``step`` (and ``reset`` when its episode ends), one call per copy;
- **env only, VectorSpread**: its own ``step``, one call for all copies (it resets ended copies itself).

Each repeat measures the four in a rotated order, so drifts in the machine's load hit them alike. Reported: copy-steps
per second (one copy's joint step) per repeat, their medians, and the medians of the per-repeat ratios. Writes
``DIR/env_speed.json``: the settings, the code version and machine (``run_context.py``), every measurement, the
summary and the CPU time.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable

import numpy as np

from sb3_deco.common.vec_env.batched import BatchedJointEnv
from sb3_deco.common.vec_env.joint import JointVecEnv
from sb3_deco_envs import spread
from sb3_deco_envs.spread_vec import VectorSpread

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from run_context import run_context  # noqa: E402

N_AGENTS = 4
WAYS = ("team, mpe2 copies", "team, VectorSpread", "env only, mpe2 copies", "env only, VectorSpread")
#: Each ratio: VectorSpread's way against the mpe2 copies' way.
RATIOS = {
    "team": ("team, VectorSpread", "team, mpe2 copies"),
    "env only": ("env only, VectorSpread", "env only, mpe2 copies"),
}


def stepper(way: str, copies: int, actions: np.ndarray) -> Callable[[], None]:
    """
    :param actions: ``(steps, N_AGENTS, copies)`` discrete actions
    :return: a function that steps the env of ``way`` through ``actions`` (built and reset beforehand)
    """
    if way.startswith("team"):
        joint: JointVecEnv | BatchedJointEnv
        if "mpe2" in way:
            joint = JointVecEnv([spread.parallel_env] * copies)
        else:
            joint = BatchedJointEnv(VectorSpread(num_envs=copies))
        joint.seed(0)
        joint.reset()

        def team_steps() -> None:
            for step in actions:
                joint.step(list(step))

        return team_steps
    if way == "env only, VectorSpread":
        batched = VectorSpread(num_envs=copies)
        names = list(batched.possible_agents)
        batched.reset(seed=0)

        def batched_steps() -> None:
            for step in actions:
                batched.step(dict(zip(names, step, strict=True)))

        return batched_steps
    envs = [spread.parallel_env() for _ in range(copies)]
    agents = list(envs[0].possible_agents)
    for k, env in enumerate(envs):
        env.reset(seed=k)

    def copy_steps() -> None:
        for step in actions:
            for k, env in enumerate(envs):
                _, _, terminated, truncated, _ = env.step({a: int(step[i, k]) for i, a in enumerate(agents)})
                if any(terminated.values()) or any(truncated.values()):
                    env.reset()

    return copy_steps


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--copies", type=int, default=8)
    parser.add_argument("--steps", type=int, default=1500, help="joint steps per measurement")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--seed", type=int, default=0, help="of the random actions")
    parser.add_argument("--out", default="results/env_speed")
    args = parser.parse_args(argv)
    cpu, wall = time.process_time(), time.perf_counter()
    actions = np.random.default_rng(args.seed).integers(5, size=(args.steps, N_AGENTS, args.copies))
    runs: dict[str, list[float]] = {way: [] for way in WAYS}
    orders = []
    for r in range(args.repeats):
        order = list(WAYS[r % len(WAYS) :] + WAYS[: r % len(WAYS)])
        orders.append(order)
        for way in order:
            run = stepper(way, args.copies, actions)
            start = time.perf_counter()
            run()
            runs[way].append(args.steps * args.copies / (time.perf_counter() - start))
        print(f"repeat {r}: " + ", ".join(f"{way} {runs[way][-1]:,.0f}" for way in WAYS), flush=True)
    summary = {
        "median_copy_steps_per_s": {way: float(np.median(values)) for way, values in runs.items()},
        "median_ratio": {
            name: float(np.median(np.divide(runs[fast], runs[slow]))) for name, (fast, slow) in RATIOS.items()
        },
    }
    result = {
        "settings": {**vars(args), "agents": N_AGENTS, "reward_mode": "private", "max_cycles": 30},
        **run_context(),
        "orders": orders,
        "copy_steps_per_s": runs,
        "summary": summary,
        "cpu_seconds": time.process_time() - cpu,
        "wall_seconds": time.perf_counter() - wall,
    }
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "env_speed.json"), "w") as f:
        json.dump(result, f, indent=2)
    for name, ratio in summary["median_ratio"].items():
        print(f"{name}: VectorSpread at {ratio:.1f}x the mpe2 copies (median of the per-repeat ratios)")
    print(f"wrote {args.out}/env_speed.json")
    return result


if __name__ == "__main__":
    main()
