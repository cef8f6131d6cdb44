"""Is a CACC team's reward estimate right in each vehicle's own direction? The own-direction R² of saved teams.

:func:`sb3_deco.common.team.diagnostics.own_direction_r2` measures, by one-step counterfactuals on copies of the
env, the share of the variance of each vehicle's own-action effect on the team reward ``r̄`` that its estimate
explains (1: right; 0: no effect predicted; below 0: a wrong one). On the credit bed that share is exact; here it is
measured on :mod:`sb3_deco_envs.cacc` in the scenario and at the reward scale the team trained on, along its own
stochastic policies, from the evaluation's first reset seed.

It reads the runs that ``examples/cacc_study.py`` saved (``<out>/runs/<scenario>_<variant>_seed<k>/``: the
``record.json`` and the ``team`` folder) for every learner with a reward estimator::

    python examples/cacc_study.py --scenarios slowdown --variants qdeco vdeco qdeco_terms vdeco_terms \\
        --budget 100000 --seeds 3 4 5 --out results/cacc_study
    python examples/cacc_own_direction.py --runs results/cacc_study/runs --out results/cacc_own_direction

and writes ``cacc_own_direction.json`` (per run: each vehicle's score, their median and minimum, the CPU time; the
code version of the measurement) and
``.png`` to ``--out``, and prints the table: per learner, the mean ± SE over seeds of the median and of the
minimum over the vehicles.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import time
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch as th  # noqa: E402
from cacc_study import VARIANTS, env_kwargs  # noqa: E402
from study_records import write_json  # noqa: E402
from study_stats import fmt_mean_se  # noqa: E402
from tune_spread import code_version  # noqa: E402

import sb3_deco  # noqa: E402
from sb3_deco.common.team.diagnostics import own_direction_r2  # noqa: E402
from sb3_deco_envs import cacc  # noqa: E402


def measure(folder: str, n_steps: int) -> dict[str, Any] | None:
    """
    :param folder: one run's folder of ``cacc_study.py``
    :param n_steps: joint steps of the probed trajectory (one episode is 600)
    :return: the run's scores, or None for a learner without a reward estimator
    """
    with open(os.path.join(folder, "record.json")) as f:
        record = json.load(f)
    algo = getattr(sb3_deco, VARIANTS[record["variant"]][1])
    if not algo.uses_reward_estimator:
        return None
    job = {**record["settings"], "scenario": record["scenario"]}
    kwargs = env_kwargs(job, train=True)  # the scale the estimate was fitted at
    start = time.process_time()
    team = sb3_deco.DecoTeam.load(os.path.join(folder, "team"), lambda: cacc.parallel_env(**kwargs), device="cpu")
    scores = own_direction_r2(team, n_steps=n_steps, seed=job["eval_seed"])
    values = [v for v in scores.values() if np.isfinite(v)]
    return {
        "variant": record["variant"], "label": record["label"], "scenario": record["scenario"],
        "seed": record["seed"], "settings": record["settings"], "n_steps": n_steps, "per_agent": scores,
        "median": float(np.median(values)) if values else None, "min": float(min(values)) if values else None,
        "cpu_seconds": time.process_time() - start,
    }  # fmt: skip


def summarise(scored: list[dict[str, Any]]) -> list[list[str]]:
    """:return: per (scenario, learner) of the runs with a score: seeds, the median's and the minimum's mean ± SE"""
    rows = []
    for scenario, variant in sorted({(m["scenario"], m["variant"]) for m in scored}):
        mine = [m for m in scored if (m["scenario"], m["variant"]) == (scenario, variant)]
        rows.append([scenario, mine[0]["label"], str(len(mine)), fmt_mean_se([m["median"] for m in mine]),
                     fmt_mean_se([m["min"] for m in mine])])  # fmt: skip
    return rows


def plot(scored: list[dict[str, Any]], path: str) -> None:
    """Each vehicle's ``1 − R²`` (the squared error of the predicted effects over the effects' own square), on a log
    scale, one marker per seed, one panel per scenario: 1 is an estimate that predicts no effect."""
    scenarios = sorted({m["scenario"] for m in scored})
    fig, axes = plt.subplots(1, len(scenarios), figsize=(7 * len(scenarios), 4), squeeze=False)
    for ax, scenario in zip(axes[0], scenarios, strict=True):
        labels = sorted({m["label"] for m in scored if m["scenario"] == scenario})
        for k, label in enumerate(labels):
            mine = [m for m in scored if (m["scenario"], m["label"]) == (scenario, label)]
            for j, m in enumerate(mine):
                values = [1 - v for v in m["per_agent"].values()]
                ax.scatter(np.arange(len(values)) + 0.15 * k, values, s=14, color=f"C{k}",
                           label=f"{label} ({len(mine)} seeds)" if j == 0 else None)  # fmt: skip
        ax.axhline(1, color="k", lw=0.8)
        ax.set_yscale("log")
        ax.set(title=f"CACC {scenario}", xlabel="vehicle", ylabel="1 − own-direction R² (1: no effect predicted)")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", nargs="+", required=True, help="folders of cacc_study.py's runs (their parent)")
    parser.add_argument("--n-steps", type=int, default=720, help="joint steps of the probed trajectory")
    parser.add_argument("--out", default="results/cacc_own_direction")
    args = parser.parse_args()
    th.set_num_threads(1)
    folders = sorted(f for parent in args.runs for f in glob.glob(os.path.join(parent, "*")) if os.path.exists(
        os.path.join(f, "team", "team.json")))  # fmt: skip
    measured = [m for m in (measure(f, args.n_steps) for f in folders) if m is not None]
    if not measured:
        raise SystemExit(f"no saved team with a reward estimator under {args.runs}")
    scored = [m for m in measured if m["median"] is not None]  # None: no vehicle's draws moved r̄
    rows = summarise(scored)
    header = ["scenario", "learner", "seeds", "median over vehicles", "minimum over vehicles"]
    print(" | ".join(header))
    for row in rows:
        print(" | ".join(row))
    os.makedirs(args.out, exist_ok=True)
    cpu = sum(m["cpu_seconds"] for m in measured)
    record = {"runs": measured, "rows": rows, "cpu_s": cpu, "code": code_version()}
    write_json(os.path.join(args.out, "cacc_own_direction.json"), record)
    plot(scored, os.path.join(args.out, "cacc_own_direction.png"))
    print(f"\nCPU time {cpu / 60:.1f} min; wrote {args.out}/cacc_own_direction.json and .png")


if __name__ == "__main__":
    main()
