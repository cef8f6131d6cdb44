"""The Spread tables, from the runs of ``examples/spread_paper.py`` kept in ``docs/studies/data``.

``examples/make_tables.py`` renders them into ``docs/studies/spread.md`` and the README. The runs are those of
``spread_paper.py --presets searched`` (``spread_searched.json.gz``: every learner at its own searched
hyperparameters), of ``--presets tuned`` (``spread_preset.json.gz``, Q-Deco's advantage study
``spread_q_advantage.json.gz``) and of ``--continuous --presets defaults`` (``spread_defaults_<budget>.json.gz``).
Each run keeps its 100 evaluation returns, on the reset seeds every run shares, so two learners are compared per
training seed on the same episodes.
"""

from __future__ import annotations

import numpy as np
from study_records import Load, Markdown
from study_stats import (
    difference_cells,
    fmt,
    fmt_mean_se,
    fmt_se,
    mean_se,
    probability_of_improvement,
    t_interval,
    verdict,
)

RECORD = "spread_searched"
#: The same study at the shipped preset, for the learners it was rerun for.
PRESET_RECORD = "spread_preset"
#: Q-Deco's default advantage (the TD(λ) target) against Eq. 5 as written, at the shipped preset.
Q_ADVANTAGE_RECORD = "spread_q_advantage"
#: Q-Deco and V-Deco at the library's defaults with Box actions, one record per budget.
DEFAULTS_RECORDS = ("spread_defaults_150k", "spread_defaults_300k")
#: The study's variant -> its row's label, in the tables' order.
LABELS = {
    "qdeco": "Q-Deco",
    "qdeco_terms": "Q-Deco, per-agent terms",
    "vdeco": "V-Deco",
    "vdeco_terms": "V-Deco, per-agent terms",
    "vindependent": "IPPO (V-Independent, state critic)",
    "qindependent": "Q-Independent",
    "qcentral": "Q-Central (the true team reward)",
    "qdecentral": "Q-Decentral (Zhang et al. 2018)",
    "qdeco_eq5": "Q-Deco, Eq. 5 as written",
}
#: The paired comparisons (A, B): Deco against the others, and the terms estimator against the paper's.
COMPARISONS = [
    ("qdeco", "vindependent"),
    ("qdeco", "qindependent"),
    ("qdeco", "qcentral"),
    ("qdeco", "qdecentral"),
    ("vdeco", "vindependent"),
    ("qdeco_terms", "qdeco"),
    ("vdeco_terms", "vdeco"),
    ("qdeco_terms", "vindependent"),
    ("qdeco_terms", "qindependent"),
    ("qdeco_terms", "qcentral"),
    ("vdeco_terms", "vindependent"),
]
#: The pairs of the preset study, and of Q-Deco's advantage study.
PRESET_COMPARISONS = [("qdeco", "qindependent"), ("qdeco", "vindependent"), ("qindependent", "vindependent")]
Q_ADVANTAGE_COMPARISONS = [("qdeco", "qdeco_eq5")]
BASELINE = "vindependent"
#: Q-Deco on the terms with the decomposed critic and 4 critic-only epochs, at Q-Deco's searched settings otherwise
#: (``spread_paper.py --critic-architecture decomposed --critic-epochs 4``); its runs pair with those of RECORD.
CRITIC_RECORD = "spread_searched_dc4"
CRITIC_LABELS = {"qdeco_terms": "Q-Deco, per-agent terms, decomposed critic, 4 critic-only epochs"}
#: Q-Deco on the terms with the step's counterfactual from the estimate (``q_advantage="estimate"``), 10 seeds.
ESTIMATE_RECORD = "spread_searched_qest"
ESTIMATE_LABELS = {"qdeco_terms": "Q-Deco, per-agent terms, the step from the estimate"}
#: Q-Deco on the terms with its critic on the agent's own observation (``critic_input="obs"``, from the settings file
#: ``docs/studies/data/tune_spread_obs/qdeco.yml``), 10 seeds.
OBS_RECORD = "spread_searched_obs"
OBS_LABELS = {"qdeco_terms": "Q-Deco, per-agent terms, critic on the own observation"}
CRITIC_COMPARED = ("qdeco_terms", "qdeco", "vindependent")
#: Q-Deco and V-Deco with the true team reward ``r̄`` in place of the consensus estimate, at their Deco's searched
#: settings (``spread_paper.py --variants qdeco_oracle vdeco_oracle``): how far any estimate of ``r̄`` could move them.
ORACLE_RECORD = "spread_searched_oracle"
ORACLE_LABELS = {
    "qdeco_oracle": "Q-Deco on the true r̄ (oracle)",
    "vdeco_oracle": "V-Deco on the true r̄ (oracle)",
}
#: (A, B) with each variant in RECORD or ORACLE_RECORD.
ORACLE_COMPARISONS = [
    ("qdeco", "qdeco_oracle"),
    ("qdeco_terms", "qdeco_oracle"),
    ("vdeco", "vdeco_oracle"),
    ("vdeco_terms", "vdeco_oracle"),
    ("qdeco_oracle", "qcentral"),
    ("qdeco_oracle", "vindependent"),
    ("vdeco_oracle", "vindependent"),
]


def runs(load: Load, record: str = RECORD) -> dict[str, dict[int, dict]]:
    """:return: variant -> training seed -> its run's record"""
    out: dict[str, dict[int, dict]] = {}
    for run in load(record)["runs"]:
        out.setdefault(run["algo"], {})[int(run["seed"])] = run
    return out


def scores(by_seed: dict[int, dict]) -> list[float]:
    """:return: each training seed's mean team return over the evaluation episodes, in seed order"""
    return [by_seed[s]["trained_mean"] for s in sorted(by_seed)]


def paired(a: dict[int, dict], b: dict[int, dict]) -> tuple[list[float], list[float], list[float]]:
    """:return: per shared training seed, A − B averaged over the shared evaluation episodes; A's and B's scores"""
    seeds = sorted(set(a) & set(b))
    diffs = [float(np.mean(np.subtract(a[s]["episode_returns"], b[s]["episode_returns"]))) for s in seeds]
    return diffs, [a[s]["trained_mean"] for s in seeds], [b[s]["trained_mean"] for s in seeds]


def _signed_mean_se(values: list[float]) -> str:
    mean, se = mean_se(values)
    return f"{fmt(mean, signed=True)} ± {fmt_se(se, mean)}"


def _interval(values: list[float]) -> str:
    low, high = t_interval(values)
    return f"[{fmt(low)}, {fmt(high)}]"


def spread_searched(load: Load, markdown: Markdown, record: str = RECORD, labels: dict[str, str] = LABELS) -> str:
    """Every learner of ``record`` (``labels`` names them): its final return over seeds, its gain over uniform
    random, its return acting with the policies' modes, its estimator's R², its CPU time."""
    by_variant = runs(load, record)
    rows = []
    for variant, label in labels.items():
        if variant not in by_variant:
            continue
        mine = by_variant[variant]
        final = scores(mine)
        gains = [mine[s]["mean_diff"] for s in sorted(mine)]
        r2 = [mine[s]["estimator_r2"] for s in sorted(mine) if mine[s]["estimator_r2"] is not None]
        cpu = float(np.median([mine[s]["cpu_seconds"] for s in mine])) / 60
        modes = [float(np.mean(mine[s]["deterministic_returns"])) for s in sorted(mine)]
        rows.append([label, str(len(mine)), fmt_mean_se(final), _interval(final), _signed_mean_se(gains),
                     fmt_mean_se(modes), f"{np.median(r2):.2f}" if r2 else "", f"{cpu:.1f}"])  # fmt: skip
    header = ["learner", "seeds", "final return, mean ± SE", "95 % interval", "gain over random, mean ± SE",
              "acting with the modes, mean ± SE", "estimator R² (median)", "CPU-minutes per run (median)"]  # fmt: skip
    return markdown(header, rows)


def spread_searched_paired(
    load: Load, markdown: Markdown, record: str = RECORD, comparisons: list[tuple[str, str]] = COMPARISONS
) -> str:
    """``comparisons`` (:data:`COMPARISONS`) in ``record``, paired per training seed on the shared evaluation
    episodes."""
    by_variant = runs(load, record)
    rows = []
    for a, b in comparisons:
        if a in by_variant and b in by_variant:
            diffs, sa, sb = paired(by_variant[a], by_variant[b])
            rows.append([f"{LABELS[a]} − {LABELS[b]}", str(len(diffs)), *difference_cells(diffs, sa, sb)])
    header = ["A − B", "seeds", "per training seed", "mean ± SE", "95 % interval", "P(A > B)"]
    return markdown(header, rows)


def spread_critic_paired(
    load: Load, markdown: Markdown, record: str = CRITIC_RECORD, labels: dict[str, str] = CRITIC_LABELS
) -> str:
    """Q-Deco on the terms in ``record`` (by default with the decomposed critic and critic-only epochs,
    :data:`CRITIC_RECORD`; ``labels`` names it) against the learners of :data:`RECORD`, paired per training seed on
    the shared evaluation episodes."""
    mine = runs(load, record)["qdeco_terms"]
    others = runs(load)
    rows = []
    for other in CRITIC_COMPARED:
        diffs, sa, sb = paired_across(mine, others[other], f"{record} and {RECORD}, for {other}")
        rows.append([f"{labels['qdeco_terms']} − {LABELS[other]}", str(len(diffs)),
                     *difference_cells(diffs, sa, sb)])  # fmt: skip
    header = ["A − B", "seeds", "per training seed", "mean ± SE", "95 % interval", "P(A > B)"]
    return markdown(header, rows)


def paired_across(a: dict[int, dict], b: dict[int, dict], what: str) -> tuple[list[float], list[float], list[float]]:
    """:func:`paired` for runs from two records, which pair only on the same evaluation episodes (reset seeds
    ``eval_seed + k``); ``what`` names them in the error otherwise."""
    shared = set(a) & set(b)
    episodes = {(r[k]["eval_seed"], len(r[k]["episode_returns"])) for r in (a, b) for k in shared}
    if len(episodes) != 1:
        raise ValueError(f"{what}: evaluated on other episodes, they do not pair")
    return paired(a, b)


def spread_oracle_paired(load: Load, markdown: Markdown) -> str:
    """:data:`ORACLE_COMPARISONS`: Deco against itself on the true team reward, and the oracles against the
    others, paired per training seed on the shared evaluation episodes."""
    by_variant = {**runs(load), **runs(load, ORACLE_RECORD)}
    labels = {**LABELS, **ORACLE_LABELS}
    rows = []
    for a, b in ORACLE_COMPARISONS:
        if a in by_variant and b in by_variant:
            diffs, sa, sb = paired_across(by_variant[a], by_variant[b], f"{a} and {b}")
            rows.append([f"{labels[a]} − {labels[b]}", str(len(diffs)), *difference_cells(diffs, sa, sb)])
    header = ["A − B", "seeds", "per training seed", "mean ± SE", "95 % interval", "P(A > B)"]
    return markdown(header, rows)


def readme_spread(load: Load, markdown: Markdown) -> str:
    """The README's table: every learner's final return, and its difference to IPPO with interval and P(> IPPO)."""
    by_variant = runs(load)
    rows = []
    for variant, label in LABELS.items():
        if variant not in by_variant:
            continue
        final = scores(by_variant[variant])
        cells = [label, fmt_mean_se(final)]
        if variant == BASELINE:
            cells += ["", "", ""]
        else:
            diffs, sa, sb = paired(by_variant[variant], by_variant[BASELINE])
            low, high = t_interval(diffs)
            word = verdict(diffs)
            cells += [
                _signed_mean_se(diffs),
                f"[{fmt(low, signed=True)}, {fmt(high, signed=True)}], {word}",
                f"{probability_of_improvement(sa, sb):.2f}",
            ]
        rows.append(cells)
    seeds = len(by_variant[BASELINE]) if BASELINE in by_variant else 0
    header = [f"learner ({seeds} seeds)", "final return, mean ± SE", "− IPPO, mean ± SE", "95 % interval",
              "P(learner > IPPO)"]  # fmt: skip
    return markdown(header, rows)


def spread_search_effect(load: Load, markdown: Markdown) -> str:
    """The searched hyperparameters against the shipped preset, per learner, paired per training seed."""
    searched, preset = runs(load), runs(load, PRESET_RECORD)
    rows = []
    for variant, label in LABELS.items():
        if variant in searched and variant in preset:
            diffs, sa, sb = paired(searched[variant], preset[variant])
            cells = difference_cells(diffs, sa, sb)[1:]  # the per-seed list is left out
            rows.append([label, str(len(diffs)), fmt_mean_se(sb), fmt_mean_se(sa), *cells])
    header = ["learner", "seeds", "preset, mean ± SE", "searched, mean ± SE", "searched − preset, mean ± SE",
              "95 % interval", "P(searched > preset)"]  # fmt: skip
    return markdown(header, rows)


def _rank(variant: str) -> int:
    """:return: ``variant``'s place in the tables' order (:data:`LABELS`), the unlabelled last"""
    return list(LABELS).index(variant) if variant in LABELS else len(LABELS)


def spread_defaults(load: Load, markdown: Markdown, records: tuple[str, ...] = DEFAULTS_RECORDS) -> str:
    """
    Each run of ``records`` (Box actions, the library's defaults): its team return, the stand-still policy's on the
    same episodes, and the paired gains over stand-still and over uniform random (± SE over the episodes).
    """
    rows = []
    for record in records:
        for run in sorted(load(record)["runs"], key=lambda r: (_rank(r["algo"]), r["seed"])):
            still, gain = run["mean_diff_vs_stand_still"], run["mean_diff"]
            rows.append([
                LABELS.get(run["algo"], run["variant"]),
                f"{run['budget'] // 1000}k",
                str(run["seed"]),
                fmt(run["trained_mean"]),
                fmt(run["stand_still_mean"]),
                f"{fmt(still, signed=True)} ± {fmt_se(run['se_diff_vs_stand_still'], still)}",
                f"{fmt(gain, signed=True)} ± {fmt_se(run['se_diff'], gain)}",
                "" if run["estimator_r2"] is None else f"{run['estimator_r2']:.2f}",
                f"{run['cpu_seconds'] / 60:.1f}",
            ])  # fmt: skip
    header = ["variant", "budget", "training seed", "team return", "stand-still", "over stand-still (± SE, paired)",
              "over uniform random (± SE, paired)", "estimator R²", "CPU-minutes"]  # fmt: skip
    return markdown(header, rows)
