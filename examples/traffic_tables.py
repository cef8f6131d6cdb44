"""The traffic-signal tables of ``docs/studies/control.md`` and the README, rendered from the kept SUMO runs.

Each renderer takes ``load_record`` (a study JSON by name, from ``docs/studies/data``) and ``markdown`` (header and
rows to a Markdown table) from ``examples/make_tables.py``, which registers them. The runs are
``examples/traffic_study.py``'s; the reward fits are ``examples/traffic_reward_fit.py``'s. Delay is in seconds and
lower is better, so a comparison's probability of improvement is ``P(A's delay < B's)``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from study_records import Load, Markdown
from study_stats import fmt, fmt_se, mean_se, probability_of_improvement, t_interval, verdict

TRAFFIC_LABELS = {
    "qdeco": "Q-Deco",
    "qdeco_kappa": "Q-Deco, κ-hop estimator (κ = 1)",
    "qdeco_terms": "Q-Deco, per-agent terms",
    "qdeco_terms_qest": "Q-Deco, per-agent terms, the step from the estimate",
    "qdeco_terms_obs": "Q-Deco, per-agent terms, critic on the own observation",
    "qdeco_obs": "Q-Deco, critic on the own observation",
    "qdeco_oracle": "Q-Deco on the true r̄ (oracle)",
    "vdeco_oracle": "V-Deco on the true r̄ (oracle)",
    "qcentral": "Q-Central",
    "qindependent_nbr": "Q-Independent, neighbourhood reward (α = 0.9)",
    "vdeco": "V-Deco",
    "vdeco_kappa": "V-Deco, κ-hop estimator (κ = 1)",
    "vdeco_terms": "V-Deco, per-agent terms",
    "vcentral": "V-Central",
    "vindependent": "V-Independent (IPPO)",
    "qdecentral": "Q-Decentral",
}
TRAFFIC_REFERENCES = {"fixed_time": "fixed time, ours", "max_pressure": "max pressure, ours"}
#: RESCO's "final" figure: the mean of a run's last 10 training episodes (stochastic policies).
FINAL_EPISODES = 10
#: The study JSON of the 5-seed runs on sumo-rl's default reward.
DEFAULT_RECORD = "traffic_grid4x4_default"
#: Deco against IPPO, the comparison the README reports.
DECO_IPPO = ("qdeco", "vindependent")


def _seconds(values: list[float]) -> str:
    mean, se = mean_se(values)
    return f"{mean:.2f} ± {se:.2f}"


def _training_mean(run: dict, metric: str, first: bool = False) -> float:
    episodes = run["training"][:5] if first else run["training"][-FINAL_EPISODES:]
    return sum(e[metric] for e in episodes) / len(episodes)


def _greedy(run: dict, metric: str) -> float:
    return float(np.mean(run["evaluation"][metric]))


def _traffic_runs(load_record: Load, name: str) -> tuple[dict[str, list[dict]], dict[str, dict]]:
    learners: dict[str, list[dict]] = {}
    references = {}
    for run in load_record(name)["runs"]:
        if run["name"] in TRAFFIC_REFERENCES:
            references[run["name"]] = run
        else:
            learners.setdefault(run["name"], []).append(run)
    for runs in learners.values():
        runs.sort(key=lambda r: r["seed"])
    return learners, references


def _reference_rows(references: dict[str, dict], width: int, first: int = 2) -> list[list[str]]:
    """The references' greedy delay and trip time, in columns ``first`` and ``first + 1`` of ``width``."""
    rows = []
    for name, label in TRAFFIC_REFERENCES.items():
        evaluation = references[name]["evaluation"]
        row = [label] + [""] * (width - 1)
        row[first], row[first + 1] = _seconds(evaluation["delay"]), _seconds(evaluation["trip_time"])
        rows.append(row)
    return rows


def traffic_kept(load_record: Load, markdown: Markdown) -> str:
    """The learners on sumo-rl's default reward kept from 3-seed runs, with the references of the same invocation."""
    learners, references = _traffic_runs(load_record, "traffic_grid4x4")
    rows = []
    for name, label in TRAFFIC_LABELS.items():
        runs = learners.get(name, [])
        if not runs:
            continue
        greedy = [_seconds([_greedy(r, m) for r in runs]) for m in ("delay", "trip_time")]
        final = [_seconds([_training_mean(r, m) for r in runs]) for m in ("delay", "trip_time")]
        cpu = sum(r["cpu_seconds"] for r in runs) / len(runs) / 60
        rows.append([label, str(len(runs)), *greedy, *final, f"{cpu:.1f} min"])
    rows += _reference_rows(references, 7)
    header = [
        "learner (kept runs)", "seeds", "greedy delay (s)", "greedy trip time (s)",
        "last 10 training episodes: delay (s)", "trip time (s)", "CPU per run",
    ]  # fmt: skip
    return markdown(header, rows)


def _learner_rows(learners: dict[str, list[dict]]) -> list[list[str]]:
    rows = []
    for name, label in TRAFFIC_LABELS.items():
        runs = learners.get(name, [])
        if not runs:
            continue
        first = mean_se([_training_mean(r, "delay", first=True) for r in runs])
        last = [_training_mean(r, "delay") for r in runs]
        greedy = [_seconds([_greedy(r, m) for r in runs]) for m in ("delay", "trip_time")]
        per_seed = ", ".join(f"{x:.1f}" for x in last)
        cpu = sum(r["cpu_seconds"] for r in runs) / len(runs) / 60
        rows.append(
            [
                label,
                str(len(runs)),
                f"{first[0]:.1f} ± {first[1]:.1f}",
                f"{_seconds(last)} ({per_seed})",
                *greedy,
                f"{cpu:.1f} min",
            ]
        )
    return rows


LEARNER_HEADER = [
    "seeds", "first 5 training episodes' delay (s)", "last 10 (s)", "greedy delay (s)", "greedy trip time (s)",
    "CPU per run",
]  # fmt: skip


def traffic_queue(load_record: Load, markdown: Markdown) -> str:
    """The learners on the normalised ``queue`` reward: first and last training episodes, and greedy policies."""
    learners, references = _traffic_runs(load_record, "traffic_grid4x4_queue_normalize")
    rows = _learner_rows(learners) + _reference_rows(references, 7, first=4)
    return markdown(["learner (`queue`, normalised)", *LEARNER_HEADER], rows)


def traffic_default(load_record: Load, markdown: Markdown) -> str:
    """Q-Deco and IPPO on sumo-rl's default reward at today's code, 5 seeds, with the references."""
    learners, references = _traffic_runs(load_record, DEFAULT_RECORD)
    rows = _learner_rows(learners) + _reference_rows(references, 7, first=4)
    return markdown(["learner (default reward)", *LEARNER_HEADER], rows)


def delay_difference_cells(a: list[float], b: list[float]) -> list[str]:
    """
    The cells of one paired comparison in delay: A − B per seed, mean ± SE, 95 % interval with its verdict (lower
    delay is ahead), and ``P(A's delay < B's)``.
    """
    diffs = [x - y for x, y in zip(a, b, strict=True)]
    mean, se = mean_se(diffs)
    low, high = t_interval(diffs)
    word = verdict([-d for d in diffs])  # verdict() reads "ahead" as a positive difference
    return [
        str(len(diffs)),
        ", ".join(fmt(d, signed=True) for d in diffs),
        f"{fmt(mean, signed=True)} ± {fmt_se(se, mean)}",
        f"[{fmt(low, signed=True)}, {fmt(high, signed=True)}], {word}",
        f"{probability_of_improvement([-x for x in a], [-y for y in b]):.2f}",
    ]


def _paired(learners: dict[str, list[dict]], a: str, b: str, metric: Callable[[dict], float]) -> list[str]:
    by_seed = {r["seed"]: r for r in learners[b]}
    runs = [r for r in learners[a] if r["seed"] in by_seed]
    return delay_difference_cells([metric(r) for r in runs], [metric(by_seed[r["seed"]]) for r in runs])


PAIRED_HEADER = ["A − B, delay (s)", "episodes", "seeds", "per seed", "mean ± SE", "95 % interval", "P(A better)"]


def _paired_rows(learners: dict[str, list[dict]], pairs: list[tuple[str, str]]) -> list[list[str]]:
    rows = []
    for a, b in pairs:
        label = f"{TRAFFIC_LABELS[a]} − {TRAFFIC_LABELS[b]}"
        rows.append(
            [label, "last 10 training episodes", *_paired(learners, a, b, lambda r: _training_mean(r, "delay"))]
        )
        rows.append([label, "greedy policy", *_paired(learners, a, b, lambda r: _greedy(r, "delay"))])
    return rows


def traffic_default_paired(load_record: Load, markdown: Markdown) -> str:
    """Q-Deco − IPPO on the default reward, paired per training seed, in training and greedy delay."""
    learners, _ = _traffic_runs(load_record, DEFAULT_RECORD)
    return markdown(PAIRED_HEADER, _paired_rows(learners, [DECO_IPPO]))


#: The normalised ``queue`` reward's comparisons: each learner against IPPO, Q-Deco against Q-Decentral, and what
#: the per-agent terms, the step from the estimate and the critic on the own observation change, and Q-Deco against
#: itself on the true team reward (where those runs exist).
QUEUE_PAIRS = [("qdeco", "vindependent"), ("vdeco", "vindependent"), ("qdecentral", "vindependent"),
               ("qdeco", "qdecentral"), ("qdeco_terms", "qdeco"), ("vdeco_terms", "vdeco"),
               ("qdeco_terms", "vindependent"), ("vdeco_terms", "vindependent"),
               ("qdeco_terms_qest", "qdeco_terms"), ("qdeco_terms_qest", "qdeco"),
               ("qdeco_terms_qest", "vindependent"), ("qdeco_terms_obs", "qdeco_terms"), ("qdeco_terms_obs", "qdeco"),
               ("qdeco_terms_obs", "vindependent"), ("qdeco_obs", "qdeco"),
               ("qdeco_obs", "vindependent"), ("qdeco_terms_obs", "qdeco_obs"), ("qdeco", "qdeco_oracle"),
               ("qdeco_terms", "qdeco_oracle"),
               ("qdeco_oracle", "vindependent"), ("vdeco", "vdeco_oracle"), ("vdeco_terms", "vdeco_oracle"),
               ("vdeco_oracle", "vindependent")]  # fmt: skip


def traffic_queue_paired(load_record: Load, markdown: Markdown) -> str:
    """Deco and Q-Decentral − IPPO, and Q-Deco − Q-Decentral, on the normalised ``queue`` reward, paired per seed."""
    learners, _ = _traffic_runs(load_record, "traffic_grid4x4_queue_normalize")
    pairs = [(a, b) for a, b in QUEUE_PAIRS if a in learners and b in learners]
    return markdown(PAIRED_HEADER, _paired_rows(learners, pairs))


#: How the table names RESCO's controllers.
RESCO_NAMES = {"MAXPRESSURE": "max pressure", "MAXWAVE (greedy)": "greedy (MAXWAVE)"}


def traffic_references(load_record: Load, markdown: Markdown) -> str:
    """The fixed-time programme and max pressure on both networks (5 SUMO seeds), beside RESCO's published figures."""
    nets = {"grid4x4": "traffic_grid4x4", "arterial4x4": "traffic_arterial4x4_references"}
    studies = {net: load_record(name) for net, name in nets.items()}
    rows = []
    for name, label in TRAFFIC_REFERENCES.items():
        row = [label]
        for study in studies.values():
            (run,) = [r for r in study["runs"] if r["name"] == name]
            row += [_seconds(run["evaluation"]["delay"]), _seconds(run["evaluation"]["trip_time"])]
        rows.append(row)
    for algo, grid in studies["grid4x4"]["resco_published"].items():
        name = RESCO_NAMES.get(algo, algo) + (" (final / best)" if "delay_best" in grid else "")
        row = [f"RESCO {name}"]
        for study in studies.values():
            figures = study["resco_published"][algo]
            delay = f"{figures['delay']:.2f}"
            if "delay_best" in figures:
                delay += f" / {figures['delay_best']:.2f}"
            row += [delay, "" if figures["trip_time"] is None else f"{figures['trip_time']:.2f}"]
        rows.append(row)
    header = ["controller", "`grid4x4` delay (s)", "trip time (s)", "`arterial4x4` delay (s)", "trip time (s)"]
    return markdown(header, rows)


#: The reward-fit columns, as ``examples/traffic_reward_fit.py`` names them.
FIT_COLUMNS = {
    "team_ridge": "`r̄` on `(s, a)`, ridge",
    "team_mlp": "`r̄` on `(s, a)`, MLP (64, 64)",
    "own_ridge": "`r^i` on `(o^i, a^i)`, ridge (median)",
    "own_mlp": "MLP (median)",
}


def traffic_reward_fit(load_record: Load, markdown: Markdown) -> str:
    """Held-out R² of a fit of each sumo-rl reward on the current step, from uniformly random signals."""
    record = load_record("traffic_reward_fit_grid4x4")
    rows = []
    for reward, scores in record["results"].items():
        label = f"`{reward}`" + (" (the default)" if reward == "diff-waiting-time" else "")
        rows.append([label, *(fmt(scores[key]) for key in FIT_COLUMNS), fmt(scores["team_lag1"])])
    return markdown(["sumo-rl reward", *FIT_COLUMNS.values(), "lag-1 autocorrelation of `r̄`"], rows)
