"""The report of the random networked MDP study (``linear_random_mdp.py``): per-variant summaries against the exact
references, the printed tables and the figures (returns, values, the option ablation)."""

from __future__ import annotations

import json
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from linear_mdp_runs import ABLATION_CONFIGS, ABLATION_ONLY, RECOMMENDED, VARIANTS, effective_options, variant_family  # noqa: E402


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
