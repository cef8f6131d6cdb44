"""The credit bed's tables, from the runs kept in ``docs/studies/data``.

``examples/make_tables.py`` renders them into ``docs/studies/credit.md``: the advantages Q-Deco's actor can follow
(:func:`credit_noise`, :func:`credit_advantages`, :func:`credit_advantage_variants`) and the reward estimator's two
forms. Each run of ``credit_assignment.py`` keeps its score curve, its final score, the joint steps to its first
score of 0.9, the gradient statistics of every rollout and its estimate's R² (against ``r̄``, and in the agent's own
direction: the share of the variance of ``E[r̄ | s, a^i] − E[r̄ | s]`` it explains).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy import stats
from study_records import Load, Markdown
from study_stats import fmt, fmt_mean_se, mean_se

FOLDER = "credit_terms"
#: (record file's suffix, mode) -> the row's label; "" is the paper's joint estimator.
LEARNERS = {
    ("", "exact"): "Eq. 5, exact advantage",
    ("", "critic"): "Q-Deco, joint estimator (the paper's)",
    ("_terms", "critic"): "Q-Deco, per-agent terms",
    ("_obs_terms", "critic"): "Q-Deco, per-agent terms, critic on the own observation",
    ("_decomposed_cep4_terms", "critic"): "Q-Deco, per-agent terms, decomposed state critic, 4 critic-only epochs",
    ("_decomposed_cep4_avg_terms", "critic"): (
        "Q-Deco, per-agent terms, decomposed state critic, 4 critic-only epochs, average reward"
    ),
    ("_decomposed_qest_terms", "critic"): (
        "Q-Deco, per-agent terms, decomposed state critic, the step from the estimate"
    ),
    ("_decomposed_qest", "critic"): (
        "Q-Deco, joint estimator (the paper's), decomposed state critic, the step from the estimate"
    ),
    ("", "vdeco"): "V-Deco, joint estimator (the paper's)",
    ("_terms", "vdeco"): "V-Deco, per-agent terms",
    ("_obs_terms", "vdeco"): "V-Deco, per-agent terms, critic on the own observation",
}
#: The advantage a Q-Deco team's actor follows (``credit_assignment.py --modes``) -> its row's label.
ADVANTAGES = {
    "exact": "Eq. 5, exact advantage",
    "critic": "Eq. 5, critic on r̂",
    "critic_team": "Eq. 5, critic on r̄",
    "return": "TD(λ) return on r̂",
    "return_exact": "return, exact baseline",
}
#: Where the runs of the advantages that the estimator study did not train (critic_team, return, return_exact) are kept.
RERUN = "credit_advantages"
#: The settings (with their defaults) that the runs of one table must share, whichever record holds them.
SETTINGS: dict[str, Any] = {"budget": None, "preset": None, "rounds": 1, "critic_architecture": "mlp",
                            "critic_epochs": 0, "critic_input": "state", "estimator_kappa": None,
                            "estimator_form": "joint", "estimator": {}}  # fmt: skip
MAIN = "credit_discrete_own_h1"  # the main bed: Discrete, own terms, bandit
EARLY = 5120  # joint steps: the first ten rollouts (``credit_assignment.EARLY``)
#: The bed's variants besides the main one: (file stem, description).
VARIANTS = {
    "credit_discrete_neighbour_h1": 'neighbour terms (`coupling="neighbour"`)',
    "credit_discrete_own_h4": "own terms over 4 steps (`horizon=4`)",
    "credit_box_own_h1": 'Box bandit (`action_type="box"`)',
}


def _runs(stem: str, load: Load) -> dict[tuple[str, str], list[dict]]:
    """:return: (suffix, mode) -> that learner's runs in the records ``stem`` and ``stem_terms``"""
    out: dict[tuple[str, str], list[dict]] = {}
    for suffix in sorted({suffix for suffix, _ in LEARNERS}):
        try:
            record = load(os.path.join(FOLDER, stem + suffix))
        except FileNotFoundError:
            continue
        for run in record["runs"]:
            out.setdefault((suffix, run["mode"]), []).append(run)
    return out


def _steps(runs: Sequence[dict], budget: int) -> str:
    """:return: the median joint steps to 0.9 (a run that never got there counts as the budget) and how many did"""
    reached = [r["steps_to_90"] for r in runs if r["steps_to_90"] is not None]
    median = float(np.median([budget if r["steps_to_90"] is None else r["steps_to_90"] for r in runs]))
    text = f"{median:,.0f}" if len(reached) * 2 > len(runs) else f"> {budget:,}"
    return f"{text} ({len(reached)}/{len(runs)})"


def _own_r2(runs: Sequence[dict]) -> str:
    """:return: the own-direction R² at the end, mean ± SE over the runs, to three decimals (it ends near 1)"""
    values = [r["own_r2"] for r in runs if r.get("own_r2") is not None]
    if not values:
        return ""
    mean, se = mean_se(values)
    return (f"{mean:.3f}" + ("" if math.isnan(se) else f" ± {se:.3f}")).replace("-", "\u2212")


def unpaired(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float, float]:
    """
    :return: the difference of the means of ``a`` and ``b`` (separate teams: nothing pairs their seeds), its
        standard error and its 95 % interval, with Student's t at the fewer seeds less one degrees of freedom (a
        conservative Welch interval)
    """
    (ma, sa), (mb, sb) = mean_se(a), mean_se(b)
    se = math.sqrt(sa**2 + sb**2)
    half = float(stats.t.ppf(0.975, min(len(a), len(b)) - 1)) * se
    return ma - mb, se, ma - mb - half, ma - mb + half


def _difference(a: Sequence[float], b: Sequence[float]) -> str:
    diff, se, low, high = unpaired(a, b)
    word = "ahead" if low > 0 else "behind" if high < 0 else f"not resolved at {min(len(a), len(b))} seeds"
    return f"{fmt(diff, signed=True)} ± {fmt(se)} [{fmt(low, signed=True)}, {fmt(high, signed=True)}], {word}"


def credit_forms(load: Load, markdown: Markdown) -> str:
    """The main bed (Discrete, own terms, bandit, ring): each learner's steps to 0.9, final score and own R²."""
    runs = _runs(MAIN, load)
    agents = sorted({r["n_agents"] for rs in runs.values() for r in rs})
    rows = []
    for n in agents:
        for key, label in LEARNERS.items():
            mine = [r for r in runs.get(key, []) if r["n_agents"] == n]
            if not mine:
                continue
            budget = int(mine[0]["budget"])
            finals = [r["final_score"] for r in mine]
            r2 = [r["estimator_r2"] for r in mine if key[1] != "exact"]
            # The exact advantage's team fits an estimator too, which its actor never reads: no R² for it.
            own = _own_r2(mine) if key[1] != "exact" else ""
            rows.append([str(n), label, str(len(mine)), _steps(mine, budget), fmt_mean_se(finals), own,
                         fmt_mean_se(r2) if r2 else ""])  # fmt: skip
    header = ["N", "learner", "seeds", "joint steps to 0.9 (reached)", "final score", "own-direction R²",
              "R² against r̄"]  # fmt: skip
    return markdown(header, rows)


#: The differences of final scores the tables give: the terms against the paper's estimator and the exact advantage,
#: the observation critic and the decomposed state critic against the plain state critic and the exact advantage, the
#: decomposed critic on the average reward against the exact advantage and the same critic discounted, the step from
#: the estimate against the exact advantage and Eq. 5's critics (and on the paper's estimator against Q-Deco on it),
#: and V-Deco's observation critic against V-Deco on the state and the exact advantage.
PAIRS = [
    (("_terms", "critic"), ("", "critic")),
    (("_terms", "critic"), ("", "exact")),
    (("_obs_terms", "critic"), ("", "exact")),
    (("_obs_terms", "critic"), ("_terms", "critic")),
    (("_decomposed_cep4_terms", "critic"), ("", "exact")),
    (("_decomposed_cep4_terms", "critic"), ("_terms", "critic")),
    (("_decomposed_cep4_avg_terms", "critic"), ("", "exact")),
    (("_decomposed_cep4_avg_terms", "critic"), ("_decomposed_cep4_terms", "critic")),
    (("_decomposed_qest_terms", "critic"), ("", "exact")),
    (("_decomposed_qest_terms", "critic"), ("_terms", "critic")),
    (("_decomposed_qest_terms", "critic"), ("_decomposed_cep4_terms", "critic")),
    (("_decomposed_qest", "critic"), ("", "critic")),
    (("_terms", "vdeco"), ("", "vdeco")),
    (("_obs_terms", "vdeco"), ("", "exact")),
    (("_obs_terms", "vdeco"), ("_terms", "vdeco")),
]


def _difference_rows(runs: dict[tuple[str, str], list[dict]]) -> list[list[str]]:
    """:return: per N and pair of :data:`PAIRS` with two or more runs on each side, the row's N, pair, seeds, cell"""
    rows = []
    for n in sorted({r["n_agents"] for rs in runs.values() for r in rs}):
        for a, b in PAIRS:
            sa = [r["final_score"] for r in runs.get(a, []) if r["n_agents"] == n]
            sb = [r["final_score"] for r in runs.get(b, []) if r["n_agents"] == n]
            if len(sa) > 1 and len(sb) > 1:
                rows.append([str(n), f"{LEARNERS[a]} − {LEARNERS[b]}", f"{len(sa)}, {len(sb)}", _difference(sa, sb)])
    return rows


def credit_forms_differences(load: Load, markdown: Markdown) -> str:
    """Final scores of the terms estimator against the paper's and against the exact advantage, per N."""
    header = ["N", "A − B", "seeds", "final score, difference of means ± SE [95 % interval]"]
    return markdown(header, _difference_rows(_runs(MAIN, load)))


def credit_variants_differences(load: Load, markdown: Markdown) -> str:
    """The same differences on the bed's other variants."""
    rows = [[text, *row] for stem, text in VARIANTS.items() for row in _difference_rows(_runs(stem, load))]
    header = ["variant", "N", "A − B", "seeds", "final score, difference of means ± SE [95 % interval]"]
    return markdown(header, rows)


def credit_variants(load: Load, markdown: Markdown) -> str:
    """The bed's other variants: the exact advantage, and Q-Deco on either estimator and each critic setting."""
    rows = []
    for stem, description in VARIANTS.items():
        runs = _runs(stem, load)
        agents = sorted({r["n_agents"] for rs in runs.values() for r in rs})
        for n in agents:
            for key in [k for k in LEARNERS if k[1] != "vdeco"]:
                mine = [r for r in runs.get(key, []) if r["n_agents"] == n]
                if not mine:
                    continue
                finals = [r["final_score"] for r in mine]
                own = _own_r2(mine) if key[1] != "exact" else ""
                rows.append([description, str(n), LEARNERS[key], str(len(mine)),
                             _steps(mine, int(mine[0]["budget"])), fmt_mean_se(finals), own])  # fmt: skip
    header = ["variant", "N", "learner", "seeds", "joint steps to 0.9 (reached)", "final score", "own-direction R²"]
    return markdown(header, rows)


#: The 4-step variant's objectives: the discount γ (0.99 is the library's, the record without a tag) or the paper's
#: average reward (no discount), and the record's tag before ``_terms``.
OBJECTIVES = {"0.01": "_g0.01", "0.5": "_g0.5", "0.9": "_g0.9", "0.99": "", "none (average reward)": "_avg"}
#: The critics of that sweep, by the suffixes their records carry before and after the objective's tag.
OBJECTIVE_CRITICS = {
    ("", ""): "state critic",
    ("_decomposed_cep4", ""): "decomposed state critic, 4 critic-only epochs",
    ("", "_qest"): "state critic, the step from the estimate",
    ("_decomposed", "_qest"): "decomposed state critic, the step from the estimate",
}


def credit_objectives(load: Load, markdown: Markdown) -> str:
    """
    The 4-step variant, Q-Deco on the terms at each discount γ and on the average reward, beside the exact advantage.
    The bed's dynamics ignore the actions, so its exact advantage is the same whatever the objective (its runs are at
    the library's 0.99); what the objective changes is what the critic has to learn besides the own action's effect.
    """
    stem = "credit_discrete_own_h4"
    exact = [r for r in load(os.path.join(FOLDER, stem))["runs"] if r["mode"] == "exact"]
    exact_finals = [r["final_score"] for r in exact]
    budget = int(exact[0]["budget"])
    rows = [[ADVANTAGES["exact"], "any", str(exact[0]["n_agents"]), str(len(exact)), _steps(exact, budget),
             fmt_mean_se(exact_finals), "", ""]]  # fmt: skip
    for (before, after), label in OBJECTIVE_CRITICS.items():
        for gamma, tag in OBJECTIVES.items():
            try:
                record = load(os.path.join(FOLDER, f"{stem}{before}{tag}{after}_terms"))
            except FileNotFoundError:
                continue
            runs = [r for r in record["runs"] if r["mode"] == "critic"]
            finals = [r["final_score"] for r in runs]
            rows.append([f"Q-Deco, per-agent terms, {label}", gamma, str(runs[0]["n_agents"]), str(len(runs)),
                         _steps(runs, budget), fmt_mean_se(finals), _own_r2(runs),
                         _difference(finals, exact_finals)])  # fmt: skip
    header = ["learner", "γ", "N", "seeds", "joint steps to 0.9 (reached)", "final score", "own-direction R²",
              "final score − exact's, ± SE [95 % interval]"]  # fmt: skip
    return markdown(header, rows)


def _advantage_runs(stem: str, load: Load) -> dict[str, list[dict]]:
    """
    :return: advantage -> its runs in the joint-estimator record ``stem`` of :data:`FOLDER` and of :data:`RERUN`
        (a run in :data:`RERUN` replaces one of the same N, seed and advantage), by N and seed
    """
    found: dict[tuple[str, int, int], dict] = {}
    settings: dict[str, Any] = {}
    for folder in (FOLDER, RERUN):
        try:
            record = load(os.path.join(folder, stem))
        except FileNotFoundError:
            continue
        mine = {key: record.get(key, default) for key, default in SETTINGS.items()}
        if settings and mine != settings:
            raise ValueError(f"{folder}/{stem} was run with {mine}, not the {settings} of the runs it joins")
        settings = mine
        for run in record["runs"]:
            if run["mode"] in ADVANTAGES:
                found[run["mode"], run["n_agents"], run["seed"]] = run
    out: dict[str, list[dict]] = {mode: [] for mode in ADVANTAGES}
    for key in sorted(found, key=lambda k: (k[1], k[2])):
        out[key[0]].append(found[key])
    return {mode: runs for mode, runs in out.items() if runs}


def _sig(x: float | None) -> str:
    """:return: ``x`` to three significant digits, with thousands separators; ∞ where no signal was found"""
    if x is None:
        return ""
    if math.isinf(x):
        return "∞"
    digits = max(0, 2 - math.floor(math.log10(abs(x)))) if x else 0
    return f"{round(x, digits):,.{digits}f}"


def _multiple(stats: Sequence[dict], mode: str, limit: float) -> float | None:
    """
    :return: the median over the rollouts in ``stats`` up to ``limit`` joint steps of ``mode``'s gradient noise
        as a multiple of the exact advantage's on the same rollout (None where no rollout measured ``mode``)
    """
    ratios = [s[f"relvar_{mode}"] / s["relvar_exact"] for s in stats
              if f"relvar_{mode}" in s and np.isfinite(s["relvar_exact"]) and s["timesteps"] <= limit]  # fmt: skip
    return float(np.median(ratios)) if ratios else None


def credit_noise(load: Load, markdown: Markdown) -> str:
    """
    The gradient noise of every advantage on the main bed, on every team's rollouts (agent 0's actor): the exact
    advantage's over the first ten rollouts, and the others' as multiples of it, over those and over whole runs.
    An advantage no team measured gets no column.
    """
    runs = _advantage_runs(MAIN, load)
    others = list(ADVANTAGES)[1:]
    rows, measured = [], set()
    for n in sorted({r["n_agents"] for rs in runs.values() for r in rs}):
        teams = [r for rs in runs.values() for r in rs if r["n_agents"] == n and r["statistics"]]
        stats = [s for r in teams for s in r["statistics"]]
        cells = {}
        for mode in others:
            whole = _multiple(stats, mode, math.inf)
            cells[mode] = "" if whole is None else f"{_sig(_multiple(stats, mode, EARLY))} / {_sig(whole)}"
            if whole is not None:
                measured.add(mode)
        early = float(np.median([s["relvar_exact"] for s in stats if s["timesteps"] <= EARLY]))
        rows.append((str(n), str(len(teams)), _sig(early), cells))
    shown = [m for m in others if m in measured]
    header = ["N", "teams", "exact Eq. 5", *(f"× `{m}`" for m in shown)]
    return markdown(header, [[*row[:3], *(row[3][m] for m in shown)] for row in rows])


def _advantage_rows(runs: dict[str, list[dict]], n: int, first: list[str]) -> list[list[str]]:
    """:return: one row per advantage trained at ``n`` agents, each starting with the cells ``first``"""
    rows = []
    for mode, label in ADVANTAGES.items():
        mine = [r for r in runs.get(mode, []) if r["n_agents"] == n]
        if not mine:
            continue
        # The learned advantage this team's actor follows, against the exact one on the same samples.
        corr = [s[f"corr_{mode}"] for r in mine for s in r["statistics"] if np.isfinite(s.get(f"corr_{mode}", np.nan))]
        rows.append([*first, label, str(len(mine)), _steps(mine, int(mine[0]["budget"])),
                     fmt_mean_se([r["final_score"] for r in mine]),
                     fmt(float(np.median(corr))) if corr else ""])  # fmt: skip
    return rows


ADVANTAGE_HEADER = ["learner", "seeds", "joint steps to 0.9 (reached)", "final score", "corr. with exact"]


def credit_advantages(load: Load, markdown: Markdown) -> str:
    """The main bed: each advantage's steps to 0.9, final score and its learned critic's correlation with exact."""
    runs = _advantage_runs(MAIN, load)
    rows = []
    for n in sorted({r["n_agents"] for rs in runs.values() for r in rs}):
        rows += _advantage_rows(runs, n, [str(n)])
    return markdown(["N", *ADVANTAGE_HEADER], rows)


def credit_advantages_differences(load: Load, markdown: Markdown) -> str:
    """Final scores of the advantages against each other on the main bed, per N, where both have 2 seeds or more."""
    runs = _advantage_runs(MAIN, load)
    pairs = [("critic", "exact"), ("critic_team", "exact"), ("return_exact", "exact"), ("critic_team", "critic"),
             ("return", "critic")]  # fmt: skip
    rows = []
    for n in sorted({r["n_agents"] for rs in runs.values() for r in rs}):
        for a, b in pairs:
            sa = [r["final_score"] for r in runs.get(a, []) if r["n_agents"] == n]
            sb = [r["final_score"] for r in runs.get(b, []) if r["n_agents"] == n]
            if len(sa) > 1 and len(sb) > 1:
                rows.append([str(n), f"{ADVANTAGES[a]} − {ADVANTAGES[b]}", f"{len(sa)}, {len(sb)}",
                             _difference(sa, sb)])  # fmt: skip
    header = ["N", "A − B", "seeds", "final score, difference of means ± SE [95 % interval]"]
    return markdown(header, rows)


def credit_advantage_variants(load: Load, markdown: Markdown) -> str:
    """The bed's other variants: each advantage's steps to 0.9, final score and critic correlation."""
    rows = []
    for stem, description in VARIANTS.items():
        runs = _advantage_runs(stem, load)
        for n in sorted({r["n_agents"] for rs in runs.values() for r in rs}):
            rows += _advantage_rows(runs, n, [description, str(n)])
    return markdown(["variant", "N", *ADVANTAGE_HEADER], rows)


def estimator_cost(load: Load, markdown: Markdown) -> str:
    """Messages, floats and CPU per rollout of the two forms (``examples/estimator_cost.py``), and their ratios."""
    record = load(os.path.join("estimator_cost", "estimator_cost"))
    rows = []
    for r in record["rows"]:
        rows.append([str(r["n_agents"]), r["form"], str(r["repeats"]),
                     f"{r['cpu_per_rollout']:.2f} (×{r['cpu_per_rollout_ratio']:.2f})",
                     f"{r['end_cpu_per_rollout']:.2f} (×{r['end_cpu_per_rollout_ratio']:.2f})",
                     f"{r['messages']:,.0f} (×{r['messages_ratio']:.2f})",
                     f"{r['floats']:,.0f} (×{r['floats_ratio']:.2f})"])  # fmt: skip
    header = ["N", "form", "teams", "CPU s per rollout", "rollout end, CPU s", "messages on edges", "floats on edges"]
    return markdown(header, rows)


def plot_forms(load: Load, path: str) -> None:
    """Every learner's mean score curve on the main bed, one panel per N, with the own-direction R² below."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = _runs("credit_discrete_own_h1", load)
    agents = sorted({r["n_agents"] for rs in runs.values() for r in rs})
    fig, axes = plt.subplots(2, len(agents), figsize=(3.6 * len(agents), 5.6), sharex=True, squeeze=False)
    colours = dict(zip(LEARNERS, ("C2", "C0", "C1", "C3", "C6", "C8", "C9", "k", "C4", "C5", "C7"), strict=True))
    for col, n in enumerate(agents):
        for key, label in LEARNERS.items():
            mine = [r for r in runs.get(key, []) if r["n_agents"] == n]
            if not mine:
                continue
            steps = np.array(mine[0]["curve"])[:, 0]
            score = np.mean([np.array(r["curve"])[:, 1] for r in mine], axis=0)
            axes[0, col].plot(steps, score, color=colours[key], label=label)
            if key[1] != "exact":
                own = np.mean([np.array(r["own_r2_curve"])[:, 1] for r in mine], axis=0)
                axes[1, col].plot(np.array(mine[0]["own_r2_curve"])[:, 0], own, color=colours[key])
        axes[0, col].axhline(0.9, color="grey", ls=":", lw=1)
        axes[0, col].set_title(f"N = {n}")
        axes[1, col].set(ylim=(-0.5, 1.05), xlabel="joint steps")
    axes[0, 0].set_ylabel("score, mean of seeds")
    axes[1, 0].set_ylabel("own-direction R², mean of seeds")
    legend: dict[str, Any] = {}  # every learner once, also those run at some N only
    for ax in axes[0]:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            legend.setdefault(label, handle)
    fig.legend(list(legend.values()), list(legend), loc="lower center", ncol=3, fontsize=8)
    fig.suptitle("credit bed, Discrete, ring: the paper's estimator against per-agent terms (R² clipped at −0.5)")
    fig.tight_layout(rect=(0, 0.12, 1, 1))
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    from make_tables import ROOT, load_record

    plot_forms(load_record, os.path.join(ROOT, "docs", "credit_terms.png"))
