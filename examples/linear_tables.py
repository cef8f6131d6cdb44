"""The random networked MDP's tables (the paper's Sec. 5.1), from the runs kept in ``docs/studies/data``.

``examples/make_tables.py`` renders them into ``docs/studies/linear.md``. The records are those of
``linear_random_mdp.py --setting paper``, ``--setting tuned`` and ``--setting realisable`` with ``--record``
(``linear_paper.json.gz``, ``linear_tuned.json.gz``, ``linear_realisable.json.gz``): each run keeps the exact
average reward ``J`` of its final policies, and each seed the exact references of its instance (J(uniform), the
linear policy class's ceiling, J*). A run's score is the share
of the gap from J(uniform) to the ceiling that it closes; two variants are compared per seed, on the same instance.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from study_records import Load, Markdown
from study_stats import MINUS, mean_se, probability_of_improvement, t_interval, verdict

#: The records, by setting: the paper's step sizes (3000 iterations) and the tuned ones (30k).
RECORDS = {"paper": "linear_paper", "tuned": "linear_tuned"}
#: The realisable instance at the tuned scales, 6000 iterations, every variant with the recommended options.
REALISABLE = "linear_realisable"
#: The paper's six variants, in the tables' order.
VARIANTS = ("Q-Deco", "Q-Central", "Q-Decentral", "V-Deco", "V-Central", "V-Decentral")
#: Every variant the realisable setting runs, in its table's order.
ALL_VARIANTS = (*VARIANTS, "Q-Independent", "V-Independent", "Q-Deco-joint")
#: The comparisons (A, B): the paper's claim is Deco's gain ≥ 0.9 × its Central counterpart's.
COMPARISONS = (("Q-Deco", "Q-Central"), ("V-Deco", "V-Central"), ("Q-Deco", "Q-Decentral"), ("V-Deco", "V-Decentral"))
#: On the realisable instance: Deco and the joint-critic and joint-reward variants against Central, and the
#: critic and reward classes against each other.
REALISABLE_COMPARISONS = (
    ("Q-Deco", "Q-Central"),
    ("Q-Deco-joint", "Q-Central"),
    ("V-Deco", "V-Central"),
    ("V-Decentral", "V-Central"),
    ("Q-Deco-joint", "Q-Deco"),
    ("V-Decentral", "V-Deco"),
    ("Q-Deco", "Q-Independent"),
)
#: The paper's target for Deco's gain over its Central counterpart's.
TARGET_RATIO = 0.9
#: The references of each instance: the record's key -> the row's label.
REFERENCES = {"J_uniform": "J(uniform)", "J_ceiling": "linear-class ceiling", "J_star": "J* (best joint policy)"}


def num(x: float, digits: int, signed: bool = False) -> str:
    """:return: ``x`` with ``digits`` decimals and a typographic minus ("n/a" for NaN)"""
    if np.isnan(x):
        return "n/a"
    if round(x, digits) == 0:
        x = 0.0
    return f"{x:{'+' if signed else ''}.{digits}f}".replace("-", MINUS)


def mean_se_cell(values: Sequence[float], digits: int, signed: bool = False) -> str:
    """:return: ``mean ± SE`` with ``digits`` decimals"""
    mean, se = mean_se(values)
    return f"{num(mean, digits, signed)} ± {num(se, digits)}"


def interval_cell(values: Sequence[float], digits: int) -> str:
    """:return: the 95 % t interval of the mean of ``values``"""
    low, high = t_interval(values)
    return f"[{num(low, digits, True)}, {num(high, digits, True)}]"


def runs(load: Load, setting: str) -> dict[str, dict[int, dict]]:
    """:return: variant -> seed -> its run's record, in the setting's record ("realisable" included)"""
    out: dict[str, dict[int, dict]] = {}
    for run in load(RECORDS.get(setting, REALISABLE))["runs"]:
        out.setdefault(run["variant"], {})[int(run["seed"])] = run
    return out


def gap_closed(by_seed: dict[int, dict]) -> list[float]:
    """:return: each seed's share of the gap J(uniform) → ceiling closed, in seed order"""
    return [by_seed[s]["gap_closed"] for s in sorted(by_seed)]


def linear_settings(load: Load, markdown: Markdown) -> str:
    """Every variant's exact J and gap closed after the paper's and the tuned step sizes, and the references."""
    data = {setting: load(name) for setting, name in RECORDS.items()}
    by_setting = {setting: runs(load, setting) for setting in RECORDS}
    rows = []
    for variant in VARIANTS:
        cells = [variant]
        for setting in RECORDS:
            mine = by_setting[setting].get(variant, {})
            if not mine:
                cells += ["", "", ""]
                continue
            closed = gap_closed(mine)
            cells += [
                str(len(mine)),
                num(float(np.median([mine[s]["J"] for s in mine])), 4),
                f"{mean_se_cell(closed, 3, True)}, {interval_cell(closed, 3)}",
            ]
        tuned = by_setting["tuned"].get(variant, {})
        cells.append(" ".join(num(x, 2, True) for x in gap_closed(tuned)))
        cpu = [[r["cpu_seconds"] for r in by_setting[s].get(variant, {}).values()] for s in RECORDS]
        cells.append(" / ".join(f"{np.median(c):.1f}" if c else "" for c in cpu))
        rows.append(cells)
    for key, label in REFERENCES.items():
        cells = [label]
        for setting in RECORDS:
            value = float(np.median([ref[key] for ref in data[setting]["references"].values()]))
            cells += ["", num(value, 4), ""]
        rows.append(cells + ["", ""])
    paper, tuned = data["paper"], data["tuned"]
    header = [
        "variant",
        "seeds",
        f"paper ({paper['iterations']:,} it., cβ = {paper['beta_scale']:g}): J, median",
        "gap closed, mean ± SE, 95 %",
        "seeds",
        f"tuned ({tuned['iterations']:,} it., cβ = {tuned['beta_scale']:g}): J, median",
        "gap closed, mean ± SE, 95 %",
        "tuned: gap closed per seed",
        "CPU s per run, paper / tuned (median)",
    ]
    return markdown(header, rows)


def ratio_cells(a: Sequence[dict], b: Sequence[dict]) -> list[str]:
    """
    Deco's gain over the other's: the ratio of the mean gains, the per-seed ratios, and the mean of the latter
    with its interval and where the paper's target 0.9 lies. Only where B's gap closed is resolved from zero: a
    ratio to a gain that may be zero says nothing.

    :param a: A's runs, one a seed
    :param b: B's runs on the same seeds
    """
    closed = [r["gap_closed"] for r in b]
    low, high = t_interval(closed)
    if not (low > 0 or high < 0):
        return ["", "", f"none: B's gap closed is not resolved from 0 at {len(b)} seeds"]
    ratios = [x["gain"] / y["gain"] for x, y in zip(a, b, strict=True)]
    of_means = float(np.mean([x["gain"] for x in a]) / np.mean([y["gain"] for y in b]))
    low, high = t_interval(ratios)
    if high < TARGET_RATIO:
        word = f"below {TARGET_RATIO}"
    elif low > TARGET_RATIO:
        word = f"above {TARGET_RATIO}"
    else:
        word = f"{TARGET_RATIO} inside, not resolved at {len(ratios)} seeds"
    return [
        num(of_means, 2, True),
        " ".join(num(x, 2, True) for x in ratios),
        f"{mean_se_cell(ratios, 2, True)}, {interval_cell(ratios, 2)}: {word}",
    ]


def paired_rows(setting: str, by_variant: dict[str, dict[int, dict]], comparisons: Sequence[tuple[str, str]]) -> list:
    """:return: one row per comparison (A, B) whose variants ran: gap closed A − B per seed, and the gain ratio"""
    rows = []
    for a, b in comparisons:
        if a not in by_variant or b not in by_variant:
            continue
        seeds = sorted(set(by_variant[a]) & set(by_variant[b]))
        ra, rb = [by_variant[a][s] for s in seeds], [by_variant[b][s] for s in seeds]
        sa, sb = [r["gap_closed"] for r in ra], [r["gap_closed"] for r in rb]
        diffs = [x - y for x, y in zip(sa, sb, strict=True)]
        rows.append(
            [
                setting,
                f"{a} − {b}",
                str(len(seeds)),
                " ".join(num(d, 3, True) for d in diffs),
                mean_se_cell(diffs, 3, True),
                f"{interval_cell(diffs, 3)}, {verdict(diffs)}",
                f"{probability_of_improvement(sa, sb):.2f}",
                *ratio_cells(ra, rb),
            ]
        )
    return rows


PAIRED_HEADER = [
    "setting",
    "A − B",
    "seeds",
    "gap closed A − B, per seed",
    "mean ± SE",
    "95 % interval",
    "P(A > B)",
    "gain A / gain B: of means",
    "per seed",
    "mean of the per-seed ratios ± SE, 95 %: against 0.9",
]


def linear_paired(load: Load, markdown: Markdown) -> str:
    """Deco against Central and Decentral per seed: gap closed A − B, and Deco's gain over the other's."""
    rows = [row for setting in RECORDS for row in paired_rows(setting, runs(load, setting), COMPARISONS)]
    return markdown(PAIRED_HEADER, rows)


def linear_realisable(load: Load, markdown: Markdown) -> str:
    """The realisable instance: every variant's gap closed, its options and its estimator's R² at the end."""
    data = load(REALISABLE)
    by_variant = runs(load, "realisable")
    rows = []
    for variant in (v for v in ALL_VARIANTS if v in by_variant):
        mine = by_variant[variant]
        closed = gap_closed(mine)
        options = ", ".join(f"{k}={v}" for k, v in sorted(mine[min(mine)]["options"].items())) or "the paper's"
        r2 = [mine[s]["curve"]["estimator_r2"][-1] for s in sorted(mine)]
        cpu = float(np.median([r["cpu_seconds"] for r in mine.values()]))
        rows.append([variant, options, str(len(mine)), f"{mean_se_cell(closed, 3, True)}, {interval_cell(closed, 3)}",
                     " ".join(num(x, 2, True) for x in closed), _median_range(r2, 2), f"{cpu:.1f}"])  # fmt: skip
    refs = data["references"].values()
    for key, label in REFERENCES.items():
        rows.append([label, "", "", num(float(np.median([ref[key] for ref in refs])), 4), "", "", ""])
    header = [
        "variant",
        "options",
        "seeds",
        f"gap closed after {data['iterations']:,} it., mean ± SE, 95 % (references: J, median)",
        "per seed",
        "on-policy R² of R(s, a; λ^i) at the end, median (range)",
        "CPU s per run (median)",
    ]
    return markdown(header, rows)


def linear_realisable_paired(load: Load, markdown: Markdown) -> str:
    """:data:`REALISABLE_COMPARISONS` on the realisable instance, paired by seed."""
    return markdown(PAIRED_HEADER, paired_rows("realisable", runs(load, "realisable"), REALISABLE_COMPARISONS))


def _median_range(values: Sequence[float | None], digits: int) -> str:
    """:return: the median of ``values`` and their range over seeds ("" where a run has none)"""
    if not values or any(v is None for v in values):
        return ""
    x = [float(v) for v in values if v is not None]
    return f"{num(float(np.median(x)), digits)} ({num(min(x), digits)} … {num(max(x), digits)})"


def linear_diagnostics(load: Load, markdown: Markdown) -> str:
    """
    What each run's critic and estimator had learned after ``values_at`` steps (3000), against the exact values of
    its own policies, and how many policy rows were near-deterministic at the end; medians (range) over seeds.
    """
    rows = []
    for setting in RECORDS:
        by_variant = runs(load, setting)
        for variant in VARIANTS:
            mine = [by_variant[variant][s] for s in sorted(by_variant.get(variant, {}))]
            if not mine:
                continue
            values = [r["values"] for r in mine]
            rows.append(
                [
                    setting,
                    variant,
                    str(len(mine)),
                    str(mine[0]["values_at"]),
                    values[0]["kind"],
                    _median_range([v["mae"] for v in values], 3),
                    _median_range([v["exact_scale"] for v in values], 3),
                    _median_range([v["learned_spread"] for v in values], 2),
                    _median_range([v.get("estimator_r2_on_policy") for v in values], 2),
                    _median_range([v.get("mu_minus_mean_r_hat") for v in values], 3),
                    _median_range([r["curve"]["saturated"][-1] for r in mine], 2),
                ]
            )
    header = [
        "setting",
        "variant",
        "seeds",
        "at step",
        "critic",
        "value MAE, median (range)",
        "exact scale, median (range)",
        "learned values' spread (SD)",
        "on-policy R² of R(s, a; λ^i)",
        "μ − on-policy mean of r̂",
        "near-deterministic policy rows at the end",
    ]
    return markdown(header, rows)
