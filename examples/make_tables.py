"""Write every results table of the docs from the run records kept in ``docs/studies/data/``.

A generated table stands in its page between two markers, ``<!-- table: NAME -->`` and ``<!-- /table -->``; this
script replaces what is between them with the table rendered from the records, so no table can drift from its
data. ``make tables`` runs it; ``--check`` writes nothing and exits 1 if any page differs from its regenerated form
(the test suite runs that check).

    python examples/make_tables.py            # rewrite the tables in place
    python examples/make_tables.py --check    # fail if a table differs from its records
"""

from __future__ import annotations

import argparse
import difflib
import gzip
import json
import math
import os
import re
import sys
from collections.abc import Callable

import benchmark_tables as bt
import credit_tables
import numpy as np
from spread_tables import (
    CRITIC_LABELS,
    CRITIC_RECORD,
    ESTIMATE_LABELS,
    ESTIMATE_RECORD,
    OBS_LABELS,
    OBS_RECORD,
    ORACLE_LABELS,
    ORACLE_RECORD,
    PRESET_COMPARISONS,
    PRESET_RECORD,
    readme_spread,
    spread_critic_paired,
    spread_oracle_paired,
    spread_search_effect,
    spread_searched,
    spread_searched_paired,
)
from study_stats import difference_cells, fmt, fmt_mean_se, mean_se, t_interval
from traffic_tables import (
    traffic_default,
    traffic_default_paired,
    traffic_kept,
    traffic_queue,
    traffic_queue_paired,
    traffic_references,
    traffic_reward_fit,
)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DATA = os.path.join("docs", "studies", "data")
MARKER = re.compile(r"(<!-- table: (?P<name>[\w-]+) -->\n)(?P<body>.*?)(<!-- /table -->)", re.S)


def load_record(name: str, root: str = ROOT) -> dict:
    """:return: the study JSON ``name`` under ``docs/studies/data`` (``name.json`` or ``name.json.gz``)"""
    path = os.path.join(root, DATA, name + ".json")
    if os.path.exists(path):
        with open(path) as f:
            return json.load(f)
    with gzip.open(path + ".gz", "rt") as f:
        return json.load(f)


def markdown(header: list[str], rows: list[list[str]]) -> str:
    """:return: a Markdown table, one line a row, ending in a newline"""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


# --- CACC (examples/cacc_study.py) ---------------------------------------------------------------------------------

CACC_LABELS = {
    "qdeco": "Q-Deco",
    "vdeco": "V-Deco",
    "qdecentral": "Q-Decentral",
    "vdecentral": "V-Decentral",
    "qcentral": "Q-Central",
    "vcentral": "V-Central",
    "qindependent": "Q-Independent",
    "vindependent": "V-Independent (IPPO)",
    "qindependent_nbr": "Q-Independent, neighbourhood reward (α = 0.8)",
    "vindependent_nbr": "V-Independent, neighbourhood reward (α = 0.8)",
    "qdeco_k": "Q-Deco, κ-hop estimator (κ = 1)",
    "vdeco_k": "V-Deco, κ-hop estimator (κ = 1)",
    "qdeco_eq5": "Q-Deco, Eq. 5 as written",
    "qdeco_k_eq5": "Q-Deco, κ-hop, Eq. 5 as written",
    "qdeco_terms": "Q-Deco, per-agent terms (κ = 1)",
    "vdeco_terms": "V-Deco, per-agent terms (κ = 1)",
    "qdeco_terms_dc4": "Q-Deco, per-agent terms (κ = 1), decomposed critic, 4 critic-only epochs",
    "qdeco_terms_qest": "Q-Deco, per-agent terms (κ = 1), the step from the estimate",
    "qdeco_terms_obs": "Q-Deco, per-agent terms (κ = 1), critic on the own observation",
    "qdeco_oracle": "Q-Deco on the true r̄ (oracle)",
    "vdeco_oracle": "V-Deco on the true r̄ (oracle)",
}
CACC_METRICS = ("team_return", "collided", "headway_error", "speed_error", "rbar")
CACC_REFERENCES = {
    "ovm(0.0, 0.0)": "`ovm(0, 0)` (hold speed)",
    "ovm(0.0, 0.5)": "`ovm(0, 0.5)`",
    "ovm(0.5, 0.0)": "`ovm(0.5, 0)`",
    "ovm(0.5, 0.5)": "`ovm(0.5, 0.5)` (the full OVM)",
    "uniform random": "uniform random",
}
#: Deco against each counterpart, then the Eq. 5 pairs.
CACC_COMPARISONS = [
    (f"{f}deco", f"{f}{other}")
    for f in "qv"
    for other in ("decentral", "central", "independent", "independent_nbr", "deco_k")
] + [("qdeco", "vindependent"), ("qdeco", "qdeco_eq5"), ("qdeco_eq5", "qdecentral"), ("qdeco_k", "qdeco_k_eq5")]
CACC_COMPARISONS += [("qdeco_terms", "qdeco"), ("vdeco_terms", "vdeco"), ("qdeco_terms", "vindependent"),
                     ("vdeco_terms", "vindependent"), ("qdeco_terms_dc4", "qdeco_terms"), ("qdeco_terms_dc4", "qdeco"),
                     ("qdeco_terms_dc4", "vindependent")]  # fmt: skip
CACC_COMPARISONS += [
    (f"qdeco_terms_{kind}", other) for kind in ("qest", "obs") for other in ("qdeco_terms", "qdeco", "vindependent")
]
CACC_COMPARISONS += [
    (f"{f}deco{kind}", other)
    for f in "qv"
    for kind, other in (("", f"{f}deco_oracle"), ("_terms", f"{f}deco_oracle"), ("_oracle", "vindependent"))
]


def _cacc_runs(scenario: str) -> dict[tuple[str, int], dict]:
    return {(r["variant"], r["seed"]): r for r in load_record("cacc_study")["runs"] if r["scenario"] == scenario}


def cacc_results(scenario: str) -> str:
    """Every learner's evaluation (mean ± SE over seeds of the per-seed means) and the fixed references."""
    runs, data = _cacc_runs(scenario), load_record("cacc_study")
    rows = []
    for variant, label in CACC_LABELS.items():
        seeds = sorted(s for v, s in runs if v == variant)
        if seeds:
            rows.append(
                [label, str(len(seeds))]
                + [fmt_mean_se([runs[variant, s]["evaluation"][m] for s in seeds]) for m in CACC_METRICS]
            )
    for key, label in CACC_REFERENCES.items():
        ref = data["summary"][scenario]["references"][key]
        rows.append([label, ""] + [fmt(ref[m]) for m in CACC_METRICS])
    header = ["learner or reference", "seeds", "team return", "collided", "headway error (m)", "speed error (m/s)", "R̄"]
    return markdown(header, rows)


def cacc_paired(scenario: str) -> str:
    """Deco against each counterpart in team return, paired per seed over the shared evaluation episodes."""
    runs = _cacc_runs(scenario)
    rows = []
    for a, b in CACC_COMPARISONS:
        seeds = sorted(s for v, s in runs if v == a and (b, s) in runs)
        if not seeds:
            continue
        score = {v: [runs[v, s]["evaluation"]["team_return"] for s in seeds] for v in (a, b)}
        diffs = []
        for s in seeds:
            ea, eb = runs[a, s]["episodes"]["team_return"], runs[b, s]["episodes"]["team_return"]
            diffs.append(mean_se([x - y for x, y in zip(ea, eb, strict=True)])[0])
        rows.append(
            [f"{CACC_LABELS[a]} − {CACC_LABELS[b]}", str(len(seeds))] + difference_cells(diffs, score[a], score[b])
        )
    header = ["A − B", "seeds", "per seed", "mean ± SE", "95 % interval", "P(A > B)"]
    return markdown(header, rows)


def cacc_own_direction() -> str:
    """Each Deco learner's own-direction R² on CACC (the median and the minimum over the vehicles), and the terms'
    difference from the joint estimator on the same training seeds (``examples/cacc_own_direction.py``)."""
    record = load_record("cacc_own_direction")["runs"]
    # A team whose every vehicle's draws left r̄ unmoved has no score (None); it is left out, as the script does.
    runs = {(r["scenario"], r["variant"], r["seed"]): r for r in record if r["median"] is not None}
    rows = []
    order = list(CACC_LABELS)
    for scenario, variant in sorted({(sc, v) for sc, v, _ in runs}, key=lambda k: (k[0], order.index(k[1]))):
        seeds = sorted(s for sc, v, s in runs if (sc, v) == (scenario, variant))
        cells = [fmt_mean_se([runs[scenario, variant, s][k] for s in seeds]) for k in ("median", "min")]
        rows.append([scenario, CACC_LABELS[variant], str(len(seeds)), *cells, "", ""])
    for scenario, variant in sorted({(sc, v) for sc, v, _ in runs if v.endswith("_terms")}):
        joint = variant.removesuffix("_terms")
        seeds = sorted(s for sc, v, s in runs if (sc, v) == (scenario, variant) and (sc, joint, s) in runs)
        if len(seeds) > 1:
            a, b = ([runs[scenario, v, s]["median"] for s in seeds] for v in (variant, joint))
            cells = difference_cells([x - y for x, y in zip(a, b, strict=True)], a, b)
            rows.append([scenario, f"{CACC_LABELS[variant]} − {CACC_LABELS[joint]}", str(len(seeds)), "", "",
                         cells[1], cells[2]])  # fmt: skip
    header = ["scenario", "learner", "seeds", "median over vehicles", "minimum over vehicles",
              "difference of medians ± SE", "95 % interval"]  # fmt: skip
    return markdown(header, rows)


# --- make bench (examples/benchmark_spread.py) ---------------------------------------------------------------------

BENCH_LABELS = {
    "recipe": "recipe (SB3 PPO, shared policy)",
    "Q-Deco": "Q-Deco",
    "V-Deco": "V-Deco",
    "IPPO": "IPPO (`VIndependent`)",
    "Q-Deco, agent by agent": "Q-Deco, agent by agent (`stack_agents=False`)",
    "Q-Deco, batched env": "Q-Deco on `VectorSpread` (batched)",
    "recipe, 2 env procs": "recipe, `num_cpus=2`",
    "Q-Deco, 2 env procs": "Q-Deco, `env_workers=2`",
    "recipe, one-pass step": "recipe on the one-pass Spread step",
    "recipe, Box": "recipe, Box actions",
    "recipe, Box, one-pass step": "recipe, Box, one-pass step",
    "Q-Deco, Box": 'Q-Deco, Box, `"nearest"` (the paper\'s setting), stacked',
    "V-Deco, Box": 'V-Deco, Box, `"nearest"`, stacked',
    "IPPO, Box": 'IPPO, Box, `"nearest"`, stacked',
}


def bench() -> str:
    """The speed table of ``make bench``: medians over the repeats, ratios as the script computes them."""
    summary = load_record("benchmark_spread")["summary"]
    rows = []
    for name, label in BENCH_LABELS.items():
        row = summary[name]
        same = row["ratio_to_same_step_recipe"]
        rows.append(
            [
                label,
                fmt(row["learn_agent_steps_per_s"]),
                f"{row['ratio_to_recipe']:.2f}",
                "" if same is None else f"{same:.2f}",
                fmt(row["collect_agent_steps_per_s"]),
                f"{row['collect_ratio_to_raw']:.2f}",
                fmt(row["team_return"]),
            ]
        )
    header = [
        "learner", "whole `learn`", "× recipe", "× same step", "collection", "× raw", "team return after 16k steps",
    ]  # fmt: skip
    return markdown(header, rows)


# --- the thread study (examples/thread_study.py) -------------------------------------------------------------------

THREAD_LEARNERS = {
    "Q-Deco": "Q-Deco, mpe2 copies",
    "Q-Deco, Box": 'Q-Deco, Box, `"nearest"`',
    "Q-Deco, batched env": "Q-Deco, `VectorSpread`",
}
THREAD_COUNTS = {"one thread": "one", "torch's own": "torch's own ({threads})"}
THREAD_CONDITIONS = ("alone", "beside a second run")


def threads() -> str:
    """Seconds of each phase of ``learn``, medians over the repeats, and the ratio to one thread."""
    data = load_record("thread_study")
    rows = []
    for condition in THREAD_CONDITIONS:
        for learner, label in THREAD_LEARNERS.items():
            for count, count_label in THREAD_COUNTS.items():
                row = data["summary"][f"{learner} | {count} | {condition}"]
                phases = [f"{row[k]:.2f}" for k in ("learn", "collection", "rollout ends", "update")]
                first = label if count == "one thread" else ""
                threads_label = count_label.format(threads=int(row["threads"]))
                rows.append([first, threads_label, condition, *phases, f"{row['ratio_to_one_thread']:.2f}"])
    header = [
        "learner", "threads", "condition", "whole `learn`", "collection", "rollout ends", "update", "× one thread",
    ]  # fmt: skip
    return markdown(header, rows)


# --- the equal tuning of the Spread learners (examples/tune_spread.py) --------------------------------------------

TUNE_KEYS = ("learning_rate", "critic_learning_rate", "n_epochs", "ent_coef", "gae_lambda",
             "estimator_learning_rate", "estimator_epochs", "consensus_rounds")  # fmt: skip


def _value(x: object) -> str:
    return f"{x:.3g}" if isinstance(x, float) else str(x)


def tune_spread() -> str:
    """Each learner's search: trials run, finished and pruned, the best score and the best trial's values."""
    data = load_record(os.path.join("tune_spread", "tune_spread"))
    rows = []
    for learner, part in data["learners"].items():
        trials = part["trials"]
        finished = [t for t in trials if t["state"] == "COMPLETE"]  # a pruned trial's value is its last report
        pruned = sum(t["state"] == "PRUNED" for t in trials)
        best = max(finished, key=lambda t: t["value"]) if finished else None
        values = [_value(best["params"][k]) if best and k in best["params"] else "" for k in TUNE_KEYS]
        score = fmt(best["value"]) if best else "n/a"
        rows.append([learner, str(len(trials)), str(len(finished)), str(pruned), score, *values])
    header = ["learner", "trials", "finished", "pruned", "best score", "actor lr", "critic lr", "epochs", "entropy",
              "λ", "estimator lr", "estimator epochs", "consensus rounds"]  # fmt: skip
    return markdown(header, rows)


# --- district energy on CityLearn (examples/energy_study.py) -------------------------------------------------------

ENERGY_LABELS = {
    "qdeco": "Q-Deco",
    "vdeco": "V-Deco",
    "ippo": 'IPPO (`VIndependent`, `critic_input="obs"`)',
    "qindependent": "Q-Independent",
    "qdecentral": "Q-Decentral",
    "vcentral": "V-Central",
}
ENERGY_KPIS = ("cost_total", "carbon_emissions_total", "ramping_average", "daily_one_minus_load_factor_average",
               "daily_peak_average", "all_time_peak_average")  # fmt: skip
ENERGY_REFERENCES = {
    "no control": "no control (batteries idle)",
    "CityLearn RBC": "CityLearn's `BasicBatteryRBC`",
    "solar-and-peak rule": "solar-and-peak rule (`SolarPeakRule`)",
}
#: Deco against IPPO (the question), then against its counterparts; saving = cost of B − cost of A.
ENERGY_COMPARISONS = [("qdeco", "ippo"), ("vdeco", "ippo"), ("qdeco", "qindependent"), ("qdeco", "qdecentral"),
                      ("vdeco", "vcentral")]  # fmt: skip


def _ratio(values: list[float]) -> str:
    """A KPI (a ratio to no control, near 1): three decimals, which tell the learners apart."""
    mean, se = mean_se(values)
    return f"{mean:.3f}" if math.isnan(se) else f"{mean:.3f} ± {se:.3f}"


def _energy_runs(reward: str) -> dict[tuple[str, int], dict]:
    data = load_record(os.path.join("energy_study", "energy_study"))
    return {(r["variant"], r["seed"]): r for r in data["runs"] if r["reward"] == reward}


def energy_results(reward: str) -> str:
    """Each learner's district cost (95 % interval) and KPIs on the held-out period, and the fixed references."""
    runs = _energy_runs(reward)
    rows = []
    for variant, label in ENERGY_LABELS.items():
        seeds = sorted(s for v, s in runs if v == variant)
        if not seeds:
            continue
        cost = [runs[variant, s]["evaluation"]["district_cost"] for s in seeds]
        low, high = t_interval(cost)
        kpis = [_ratio([runs[variant, s]["evaluation"][k] for s in seeds]) for k in ENERGY_KPIS]
        r2 = [runs[variant, s]["estimator_r2_final"] for s in seeds]
        cpu = sum(runs[variant, s]["cpu_seconds"] for s in seeds) / len(seeds)
        r2_cell = "" if any(x is None for x in r2) else fmt_mean_se(r2)
        own = [runs[variant, s].get("own_direction_r2") for s in seeds]  # per building; the median is robust
        own_cell = "" if None in own else fmt_mean_se([float(np.median(list(o.values()))) for o in own])
        rows.append([label, str(len(seeds)), fmt_mean_se(cost), f"[{fmt(low)}, {fmt(high)}]", *kpis, r2_cell,
                     own_cell, f"{cpu:.0f} s"])  # fmt: skip
    references = load_record(os.path.join("energy_study", "energy_study"))["references"]
    for key, label in ENERGY_REFERENCES.items():
        ref = references[key]
        rows.append([label, "", fmt(ref["district_cost"]), "", *[_ratio([ref[k]]) for k in ENERGY_KPIS], "", "", ""])
    header = ["learner or reference", "seeds", "district cost", "95 % interval", "cost", "emissions", "ramping",
              "1 − load factor", "daily peak", "all-time peak", "estimator R²", "own-direction R²",
              "CPU per run"]  # fmt: skip
    return markdown(header, rows)


def energy_paired() -> str:
    """Deco against IPPO and its counterparts in district cost saved, paired per seed (one held-out period)."""
    rows = []
    for reward in ("coupled", "private"):
        runs = _energy_runs(reward)
        for a, b in ENERGY_COMPARISONS:
            seeds = sorted(s for v, s in runs if v == a and (b, s) in runs)
            if not seeds:
                continue
            cost = {v: [runs[v, s]["evaluation"]["district_cost"] for s in seeds] for v in (a, b)}
            saved = [y - x for x, y in zip(cost[a], cost[b], strict=True)]
            cells = difference_cells(saved, [-c for c in cost[a]], [-c for c in cost[b]])
            rows.append([reward, f"{ENERGY_LABELS[a]} − {ENERGY_LABELS[b]}", str(len(seeds)), *cells])
    header = ["reward", "A − B", "seeds", "cost saved by A, per seed", "mean ± SE", "95 % interval", "P(A cheaper)"]
    return markdown(header, rows)


#: Every generated table: name -> (page, what renders it).
TABLES: dict[str, tuple[str, Callable[[], str]]] = {
    "cacc-catchup": ("docs/studies/control.md", lambda: cacc_results("catchup")),
    "cacc-slowdown": ("docs/studies/control.md", lambda: cacc_results("slowdown")),
    "cacc-catchup-paired": ("docs/studies/control.md", lambda: cacc_paired("catchup")),
    "cacc-slowdown-paired": ("docs/studies/control.md", lambda: cacc_paired("slowdown")),
    "cacc-own-direction": ("docs/studies/control.md", cacc_own_direction),
    "bench": ("docs/benchmarks.md", bench),
    "bench-phases": ("docs/benchmarks.md", lambda: bt.bench_phases(load_record, markdown)),
    "env-speed": ("docs/benchmarks.md", lambda: bt.env_speed(load_record, markdown)),
    "threads": ("docs/benchmarks.md", threads),
    "traffic-kept": ("docs/studies/control.md", lambda: traffic_kept(load_record, markdown)),
    "traffic-queue": ("docs/studies/control.md", lambda: traffic_queue(load_record, markdown)),
    "traffic-queue-paired": ("docs/studies/control.md", lambda: traffic_queue_paired(load_record, markdown)),
    "traffic-references": ("docs/studies/control.md", lambda: traffic_references(load_record, markdown)),
    "traffic-default": ("docs/studies/control.md", lambda: traffic_default(load_record, markdown)),
    "traffic-default-paired": ("docs/studies/control.md", lambda: traffic_default_paired(load_record, markdown)),
    "traffic-reward-fit": ("docs/studies/control.md", lambda: traffic_reward_fit(load_record, markdown)),
    "tune-spread": ("docs/studies/spread.md", tune_spread),
    "energy-coupled": ("docs/guide/energy.md", lambda: energy_results("coupled")),
    "energy-private": ("docs/guide/energy.md", lambda: energy_results("private")),
    "energy-paired": ("docs/guide/energy.md", energy_paired),
    "credit-noise": ("docs/studies/credit.md", lambda: credit_tables.credit_noise(load_record, markdown)),
    "credit-advantages": ("docs/studies/credit.md", lambda: credit_tables.credit_advantages(load_record, markdown)),
    "credit-advantages-differences": (
        "docs/studies/credit.md",
        lambda: credit_tables.credit_advantages_differences(load_record, markdown),
    ),
    "credit-advantage-variants": (
        "docs/studies/credit.md",
        lambda: credit_tables.credit_advantage_variants(load_record, markdown),
    ),
    "credit-forms": ("docs/studies/credit.md", lambda: credit_tables.credit_forms(load_record, markdown)),
    "credit-forms-differences": (
        "docs/studies/credit.md",
        lambda: credit_tables.credit_forms_differences(load_record, markdown),
    ),
    "credit-variants": ("docs/studies/credit.md", lambda: credit_tables.credit_variants(load_record, markdown)),
    "credit-objectives": ("docs/studies/credit.md", lambda: credit_tables.credit_objectives(load_record, markdown)),
    "credit-variants-differences": (
        "docs/studies/credit.md",
        lambda: credit_tables.credit_variants_differences(load_record, markdown),
    ),
    "estimator-cost": ("docs/studies/credit.md", lambda: credit_tables.estimator_cost(load_record, markdown)),
    "spread-searched": ("docs/studies/spread.md", lambda: spread_searched(load_record, markdown)),
    "spread-searched-paired": ("docs/studies/spread.md", lambda: spread_searched_paired(load_record, markdown)),
    "spread-critic": (
        "docs/studies/spread.md",
        lambda: spread_searched(load_record, markdown, CRITIC_RECORD, CRITIC_LABELS),
    ),
    "spread-critic-paired": ("docs/studies/spread.md", lambda: spread_critic_paired(load_record, markdown)),
    "spread-estimate": (
        "docs/studies/spread.md",
        lambda: spread_searched(load_record, markdown, ESTIMATE_RECORD, ESTIMATE_LABELS),
    ),
    "spread-estimate-paired": (
        "docs/studies/spread.md",
        lambda: spread_critic_paired(load_record, markdown, ESTIMATE_RECORD, ESTIMATE_LABELS),
    ),
    "spread-obs": ("docs/studies/spread.md", lambda: spread_searched(load_record, markdown, OBS_RECORD, OBS_LABELS)),
    "spread-obs-paired": (
        "docs/studies/spread.md",
        lambda: spread_critic_paired(load_record, markdown, OBS_RECORD, OBS_LABELS),
    ),
    "spread-oracle": (
        "docs/studies/spread.md",
        lambda: spread_searched(load_record, markdown, ORACLE_RECORD, ORACLE_LABELS),
    ),
    "spread-oracle-paired": ("docs/studies/spread.md", lambda: spread_oracle_paired(load_record, markdown)),
    "spread-search-effect": ("docs/studies/spread.md", lambda: spread_search_effect(load_record, markdown)),
    "spread-preset": ("docs/studies/spread.md", lambda: spread_searched(load_record, markdown, PRESET_RECORD)),
    "spread-preset-paired": (
        "docs/studies/spread.md",
        lambda: spread_searched_paired(load_record, markdown, PRESET_RECORD, PRESET_COMPARISONS),
    ),
    "readme-spread": ("README.md", lambda: readme_spread(load_record, markdown)),
}


def regenerate(text: str, page: str) -> str:
    """
    :param text: a page's Markdown
    :param page: its path, relative to the repository
    :return: the page with every marked table rendered anew
    :raises KeyError: for a marker whose table is not in :data:`TABLES`, or one registered for another page
    """

    def render(match: re.Match[str]) -> str:
        name = match.group("name")
        if name not in TABLES or TABLES[name][0] != page:
            raise KeyError(f"{page}: no table {name!r} is registered for this page in examples/make_tables.py")
        return match.group(1) + TABLES[name][1]() + match.group(4)

    return MARKER.sub(render, text)


def pages() -> list[str]:
    """:return: the pages that hold generated tables"""
    return sorted({page for page, _ in TABLES.values()})


def missing_markers(root: str = ROOT) -> list[str]:
    """:return: the registered tables whose page holds no marker for them"""
    found = set()
    for page in pages():
        with open(os.path.join(root, page)) as f:
            found |= {m.group("name") for m in MARKER.finditer(f.read())}
    return sorted(set(TABLES) - found)


def main(argv: list[str] | None = None, root: str = ROOT) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--check", action="store_true", help="write nothing; exit 1 if a table differs")
    args = parser.parse_args(argv)
    status = 0
    for name in missing_markers(root):
        print(f"{TABLES[name][0]}: no marker for table {name!r}", file=sys.stderr)
        status = 1
    for page in pages():
        path = os.path.join(root, page)
        with open(path) as f:
            text = f.read()
        new = regenerate(text, page)
        if new == text:
            continue
        if args.check:
            diff = difflib.unified_diff(
                text.splitlines(), new.splitlines(), page, page + " (from records)", lineterm=""
            )
            print("\n".join(diff), file=sys.stderr)
            status = 1
        else:
            with open(path, "w") as f:
                f.write(new)
            print(f"rewrote the tables of {page}")
    if args.check and status:
        print("a table differs from its records: run `make tables`", file=sys.stderr)
    return status


if __name__ == "__main__":
    sys.exit(main())
