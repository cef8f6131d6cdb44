"""The tables of the benchmarks page (``docs/benchmarks.md``), from the run records kept in ``docs/studies/data``.

``examples/make_tables.py`` renders them between their markers. The records, and the commands that write them:

- ``benchmark_spread.json``: ``make bench`` (``benchmark_spread.py``), the phases of ``learn``;
- ``demo/<run>.json``: ``train_spread.py --record`` (``make demo``'s script), one file a run: Q-Deco on seeds 0–2,
  the same with Eq. 5 as written (``--q-advantage critic``), V-Deco and Q-Deco without consensus on seed 0;
- ``zoo_table.json``: ``zoo_table.py``, every zoo env but pistonball, each learner, one seed;
- ``env_speed.json``: ``env_speed.py``, bare stepping of mpe2 copies and ``VectorSpread``;
- ``scale_agents.json``: ``scale_agents.py``, time per iteration from 10 to 100 agents, and the learning runs.

Every table of a timing record ends with a line naming the code version and the machine it ran on.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
from study_records import Load, Markdown
from study_stats import MINUS, difference_cells, fmt, fmt_mean_se, fmt_se, mean_se, t_interval

DEMO_DIR = "demo"
DEMO_SEEDS = (0, 1, 2)
#: ``train_spread.py``'s run tags of the demo's records (``demo/<tag>_seed<k>.json``) and their rows' labels.
DEMO_DEFAULT, DEMO_EQ5 = "qdeco", "qdeco_qadv-critic"
DEMO_VARIANTS = {
    "qdeco": "Q-Deco (`make demo`)",
    "vdeco": "V-Deco (`--algo vdeco`)",
    "qdeco_noconsensus": "Q-Deco, consensus off (`--no-consensus`)",
}


def demo_run(load: Load, tag: str, seed: int) -> dict[str, Any]:
    """:return: the record of ``train_spread.py`` run ``tag`` on training seed ``seed``"""
    return load(os.path.join(DEMO_DIR, f"{tag}_seed{seed}"))


def context_line(records: list[dict[str, Any]], cpu_seconds: float) -> str:
    """:return: the line under a table: the commits and machines of ``records``, and their CPU time in all"""
    commits = sorted({(r["code"].get("git") or "unknown")[:7] for r in records})
    machines = sorted({f"{r['machine']['cpu']} ({r['machine']['cores']} cores)" for r in records})
    torches = sorted({r["machine"]["torch"] for r in records})
    return (
        f"\nCommit {', '.join(f'`{c}`' for c in commits)}, on {'; '.join(machines)}, torch {', '.join(torches)}; "
        f"{cpu_seconds / 60:.1f} CPU-minutes in all.\n"
    )


def _dec(x: float, digits: int) -> str:
    """:return: ``x`` with ``digits`` decimals and a typographic minus"""
    return f"{x:.{digits}f}".replace("-", MINUS)


def _signed(values: list[float]) -> str:
    mean, se = mean_se(values)
    return f"{fmt(mean, signed=True)} ± {fmt_se(se, mean)}"


def _gain(run: dict[str, Any]) -> str:
    return f"{fmt(run['mean_diff'], signed=True)} ± {fmt_se(run['se_diff'], run['mean_diff'])}"


def _train_time(run: dict[str, Any]) -> str:
    return f"{run['train_cpu_seconds']:.0f} ({run['train_seconds']:.0f})"


def _returns(run: dict[str, Any]) -> str:
    return f"{fmt(run['trained_mean'])} ± {fmt(run['trained_std'])}"


def _r2(run: dict[str, Any]) -> list[float]:
    return list(run["estimator_r2"].values())


def _paired(a: dict[str, Any], b: dict[str, Any]) -> tuple[float, float]:
    """:return: A − B over the evaluation episodes they share (the same reset seeds), mean and SE"""
    if a["eval_reset_seeds"] != b["eval_reset_seeds"]:
        raise ValueError("the two runs were evaluated on different reset seeds")
    return mean_se(np.subtract(a["episodes"]["returns"], b["episodes"]["returns"]).tolist())


def demo(load: Load, markdown: Markdown) -> str:
    """``make demo`` on each training seed: the reloaded team against the uniform random policy, paired."""
    runs = [demo_run(load, DEMO_DEFAULT, s) for s in DEMO_SEEDS]
    rows = []
    for seed, run in zip(DEMO_SEEDS, runs, strict=True):
        r2 = _dec(float(np.mean(_r2(run))), 3)
        rows.append([f"seed {seed}", _returns(run), fmt(run["random_mean"]), _gain(run), r2, _train_time(run)])
    gains = [r["mean_diff"] for r in runs]
    if len(runs) > 1:  # one seed has no spread over seeds to report
        low, high = t_interval(gains)
        rows.append([f"{len(runs)} seeds, mean ± SE", fmt_mean_se([r["trained_mean"] for r in runs]),
                     fmt(float(np.mean([r["random_mean"] for r in runs]))),
                     f"{_signed(gains)}, 95 % [{fmt(low, signed=True)}, {fmt(high, signed=True)}]",
                     fmt_mean_se([float(np.mean(_r2(r))) for r in runs]), ""])  # fmt: skip
    header = ["Q-Deco, `make demo`", "team return (± std of episodes)", "random, same reset seeds",
              "paired gain over random (± SE)", "estimator R² (mean of agents)",
              "training: CPU s (wall s)"]  # fmt: skip
    return markdown(header, rows) + context_line(runs, sum(r["cpu_seconds"] for r in runs))


def demo_advantages(load: Load, markdown: Markdown) -> str:
    """The demo under its default advantage (the TD(λ) target) against Eq. 5 as written, paired per seed."""
    target = [demo_run(load, DEMO_DEFAULT, s) for s in DEMO_SEEDS]
    eq5 = [demo_run(load, DEMO_EQ5, s) for s in DEMO_SEEDS]
    rows, diffs = [], []
    for seed, a, b in zip(DEMO_SEEDS, target, eq5, strict=True):
        diff, se = _paired(a, b)
        diffs.append(diff)
        rows.append([f"seed {seed}", _gain(a), _gain(b), f"{fmt(diff, signed=True)} ± {fmt_se(se, diff)}", "", ""])
    cells = difference_cells(diffs, [r["trained_mean"] for r in target], [r["trained_mean"] for r in eq5])
    rows.append([f"{len(diffs)} seeds", _signed([r["mean_diff"] for r in target]),
                 _signed([r["mean_diff"] for r in eq5]), cells[1], cells[2], cells[3]])  # fmt: skip
    header = ["Q-Deco, `make demo`", "TD(λ) target (the default): gain over random",
              "Eq. 5 as written: gain over random", "target − Eq. 5, paired (± SE)", "95 % interval",
              "P(target > Eq. 5)"]  # fmt: skip
    return markdown(header, rows) + context_line(eq5, sum(r["cpu_seconds"] for r in eq5))


def demo_variants(load: Load, markdown: Markdown) -> str:
    """V-Deco and the ablation without consensus on seed 0, against ``make demo``'s seed 0 on the same episodes."""
    base = demo_run(load, DEMO_DEFAULT, 0)
    rows, runs = [], []
    for tag, label in DEMO_VARIANTS.items():
        run = demo_run(load, tag, 0)
        runs.append(run)
        r2 = _r2(run)
        diff, se = _paired(run, base)
        versus = "" if tag == DEMO_DEFAULT else f"{fmt(diff, signed=True)} ± {fmt_se(se, diff)}"
        rows.append(
            [label, _returns(run), _gain(run), versus, f"{_dec(min(r2), 2)} … {_dec(max(r2), 2)}", _train_time(run)]
        )
    header = ["run (seed 0)", "team return (± std of episodes)", "paired gain over random (± SE)",
              "− Q-Deco, paired (± SE)", "estimator R² (agents' range)", "training: CPU s (wall s)"]  # fmt: skip
    # The CPU time of the runs this table adds to the demo's (whose seed 0 is counted there).
    return markdown(header, rows) + context_line(runs, sum(r["cpu_seconds"] for r in runs[1:]))


# --- the zoo (zoo_table.py) -----------------------------------------------------------------------------------------

ZOO_LEARNERS = ("Q-Deco", "V-Deco", "IPPO")


def _is_mpe2(env: str) -> bool:
    return env.startswith(("simple_", "collect_treasure"))


def zoo(load: Load, markdown: Markdown) -> str:
    """Every zoo env and learner: speed, CPU, memory, and the gain over random on the same reset seeds."""
    data = load("zoo_table")
    rows = []
    for r in data["runs"]:
        if "error" in r:
            rows.append([r["env"], r["learner"], "", f"{r['budget']:,}", "", "", "", f"failed: {r['error']}"])
            continue
        speed = r["steps_per_s"]
        rows.append([r["env"], f"{r['learner']} (seed {r['seed']})", str(r["agents"]), f"{r['budget']:,}",
                     f"{speed:,.{0 if speed >= 10 else 2}f}", f"{r['cpu_s']:,.0f}", f"{r['peak_rss_gib']:.2f}",
                     f"{fmt(r['gain'], signed=True)} ± {fmt_se(r['gain_se'], r['gain'])}"])  # fmt: skip
    header = ["env", "learner", "agents", "joint steps", "joint steps/s", "CPU s", "peak RSS (GiB)",
              "gain over random (± SE)"]  # fmt: skip
    gain = {(r["env"], r["learner"]): r["gain"] for r in data["runs"] if "error" not in r}
    mpe2 = sorted({env for env, _ in gain if _is_mpe2(env)})
    behind = []
    for learner in ZOO_LEARNERS[:2]:
        both = [env for env in mpe2 if (env, learner) in gain and (env, "IPPO") in gain]
        behind.append(f"{learner} on {sum(gain[env, learner] < gain[env, 'IPPO'] for env in both)} of {len(both)}")
    episodes = data["runs"][0]["eval_episodes"]
    counts = (
        f"\nOn the mpe2 tasks the greedy team gains less than IPPO's with {' and '.join(behind)} (one seed and "
        f"{episodes} episodes each: not a comparison across seeds).\n"
    )
    return markdown(header, rows) + counts + context_line([data], data["cpu_s_total"])


# --- bare stepping (env_speed.py) -----------------------------------------------------------------------------------


def env_speed(load: Load, markdown: Markdown) -> str:
    """Copy-steps per second of mpe2 copies and ``VectorSpread``, medians over the repeats, and their ratio."""
    data = load("env_speed")
    median, ratio = data["summary"]["median_copy_steps_per_s"], data["summary"]["median_ratio"]
    labels = {
        "team": "the team steps them (`JointVecEnv` / `BatchedJointEnv`: stacking, state rows, rewards, auto-reset)",
        "env only": f"the env's own `step` only ({data['settings']['copies']} `step` calls against one)",
    }
    rows = [[label, f"{median[f'{way}, mpe2 copies']:,.0f}", f"{median[f'{way}, VectorSpread']:,.0f}",
             f"{ratio[way]:.1f}×"] for way, label in labels.items()]  # fmt: skip
    header = ["stepped as", "mpe2 copies (`PrivateSpread`, one-pass step)", "`VectorSpread`",
              "ratio (median of the per-repeat ratios)"]  # fmt: skip
    settings = data["settings"]
    line = context_line([data], data["cpu_seconds"]).strip()
    return markdown(header, rows) + (
        f"\nCopy-steps per second, medians of {settings['repeats']} repeats of {settings['steps']:,} joint steps. "
        f"{line}\n"
    )


# --- from 10 to 100 agents (scale_agents.py) -------------------------------------------------------------------------

SCALE_COLUMNS = (("ring", "joint"), ("ring", "kappa=1"), ("random", "joint"), ("random", "kappa=1"))


def _scale_rows(data: dict[str, Any]) -> dict[tuple[int, str, str], dict[str, Any]]:
    return {(r["n_agents"], r["graph"], r["estimator"]): r for r in data["rows"]}


def _column_label(graph: str, estimator: str) -> str:
    return f"{graph}, {'κ = 1' if estimator == 'kappa=1' else estimator}"


def scale(load: Load, markdown: Markdown) -> str:
    """Seconds per iteration (medians), by N, graph and estimator; the growth and the fitted exponent of N."""
    data = load("scale_agents")
    rows, sizes = _scale_rows(data), sorted({r["n_agents"] for r in data["rows"]})
    table = []
    for n in sizes:
        params = " / ".join(f"{rows[n, 'ring', e]['estimator_params']:,}" for e in ("joint", "kappa=1"))
        table.append([str(n), *(f"{rows[n, g, e]['iteration_s']:.2f}" for g, e in SCALE_COLUMNS), params])
    growth = [data["growth"][f"{g}/{e}"] for g, e in SCALE_COLUMNS]
    table.append([f"growth {sizes[0]} → {sizes[-1]}", *(f"{x['iteration']:.1f}×" for x in growth), ""])
    table.append(["fitted exponent of N", *(f"{x['iteration_exponent']:.2f}" for x in growth), ""])
    header = ["N", *(_column_label(g, e) for g, e in SCALE_COLUMNS), "estimator parameters (joint / κ = 1)"]
    iterations = data["args"]["iterations"]
    line = context_line([data], data["cpu_seconds"]).strip()
    return markdown(header, table) + f"\nSeconds per iteration, medians of {iterations} iterations. {line}\n"


def scale_rounds(load: Load, markdown: Markdown) -> str:
    """Milliseconds per consensus round (medians), by N, graph and estimator, and their growth."""
    data = load("scale_agents")
    rows, sizes = _scale_rows(data), sorted({r["n_agents"] for r in data["rows"]})
    table = [[str(n), *(f"{1e3 * rows[n, g, e]['round_s']:.1f}" for g, e in SCALE_COLUMNS)] for n in sizes]
    growth = [data["growth"][f"{g}/{e}"]["consensus_round"] for g, e in SCALE_COLUMNS]
    table.append([f"growth {sizes[0]} → {sizes[-1]}", *(f"{x:.1f}×" for x in growth)])
    header = ["N", *(_column_label(g, e) for g, e in SCALE_COLUMNS)]
    return markdown(header, table) + f"\nMilliseconds per round, medians of {data['args']['rounds']} rounds.\n"


def scale_learning(load: Load, markdown: Markdown) -> str:
    """The learning runs: average team reward per step, first iteration and last quarter, and the estimator's R²."""
    data = load("scale_agents")
    learning, args = data["learning"], data["args"]
    rows = [["uniform random actions", "", f"{learning['random_policy_reward']:.3f}", "", ""]]
    for name in ("joint", "kappa=1"):
        run = learning[name]
        rows.append([_column_label("ring", name).removeprefix("ring, "), f"{run['first_iteration_reward']:.3f}",
                     f"{run['last_quarter_reward']:.3f}", _dec(run["estimator_r2"], 2),
                     f"{run['seconds']:.0f}"])  # fmt: skip
    header = ["estimator", "first iteration", "last quarter", "estimator R² (last)", "wall s"]
    return markdown(header, rows) + (
        f"\nAverage team reward per step; N = {args['learn_size']} on the ring, {args['learn_steps']:,} joint steps, "
        f"seed {args['seed']} (one seed: not a comparison across seeds).\n"
    )


# --- make bench's phases (benchmark_spread.py) -----------------------------------------------------------------------


def _phases(runs: list[dict[str, Any]]) -> dict[str, float]:
    """:return: the medians over the repeats of each phase's seconds (the update is what the other two leave)"""
    update = [r["seconds"] - r["collect_seconds"] - r["estimator_and_consensus_seconds"] for r in runs]
    return {
        "collection": float(np.median([r["collect_seconds"] for r in runs])),
        "rollout ends": float(np.median([r["estimator_and_consensus_seconds"] for r in runs])),
        "update": float(np.median(update)),
        "learn": float(np.median([r["seconds"] for r in runs])),
    }


def bench_phases(load: Load, markdown: Markdown) -> str:
    """Q-Deco's ``learn`` against the recipe on the same env step, phase by phase, per ``make bench`` budget."""
    data = load("benchmark_spread")
    deco, recipe = _phases(data["runs"]["Q-Deco"]), _phases(data["runs"]["recipe, one-pass step"])
    steps = int(data["summary"]["Q-Deco"]["gradient_steps_per_agent"])
    threads = {1: "one", 2: "two"}.get(int(data["threads"]), str(data["threads"]))
    rows = [
        ["collection (acting, stepping, storing)", f"{deco['collection']:.1f} s", f"{recipe['collection']:.1f} s"],
        ["rollout ends (estimator fits, consensus, the advantages' critic passes)", f"{deco['rollout ends']:.1f} s",
         "none" if recipe["rollout ends"] == 0 else f"{recipe['rollout ends']:.1f} s"],
        [f"actor-critic update, {steps} gradient steps per network", f"{deco['update']:.1f} s (one thread)",
         f"{recipe['update']:.1f} s ({threads} threads)"],
        ["whole `learn`", f"{deco['learn']:.1f} s", f"{recipe['learn']:.1f} s"],
    ]  # fmt: skip
    return markdown(["phase", "Q-Deco", "recipe on the same step"], rows)
