"""The scale study's tables (Spread, observations ×50 and rewards ×100), from the runs kept in ``docs/studies/data``.

``examples/make_tables.py`` renders them into ``docs/studies/scales.md``. The record is that of ``scale_study.py
--record`` (``scale_study.json.gz``): each run keeps the evaluation returns of its trained team and of the uniform
random policy on the same reset seeds, so a run's gain over random, and two settings' difference per training seed,
are paired over the same episodes.
"""

from __future__ import annotations

import numpy as np
from study_records import Load, Markdown
from study_stats import difference_cells, fmt, fmt_mean_se, fmt_se, mean_se, t_interval, verdict

RECORD = "scale_study"
#: The study's settings -> the rows' labels.
LABELS = {
    "plain": "shipped env, defaults",
    "plain+normalize": "shipped env, `normalize=True`",
    "scaled": "×50 / ×100, defaults",
    "scaled+normalize": "×50 / ×100, `normalize=True`",
}
#: The paired comparisons (A, B).
COMPARISONS = (
    ("plain+normalize", "plain", "shipped env: `normalize=True` − defaults"),
    ("scaled+normalize", "scaled", "×50 / ×100: `normalize=True` − defaults"),
    ("scaled+normalize", "plain+normalize", "`normalize=True`: ×50 / ×100 − shipped env"),
    ("scaled", "plain", "defaults: ×50 / ×100 − shipped env"),
)


def runs(load: Load) -> dict[str, dict[int, dict]]:
    """:return: setting -> training seed -> its run's record"""
    out: dict[str, dict[int, dict]] = {}
    for run in load(RECORD)["runs"]:
        out.setdefault(run["setting"], {})[int(run["seed"])] = run
    return out


def gains(by_seed: dict[int, dict]) -> list[float]:
    """:return: each finished run's gain over random (mean over the shared evaluation episodes), in seed order"""
    return [
        float(np.mean(np.subtract(r["episode_returns"], r["random_returns"])))
        for _, r in sorted(by_seed.items())
        if r["outcome"] == "finished"
    ]


def scale_gains(load: Load, markdown: Markdown) -> str:
    """Every setting: its gain over random per seed and over seeds, the interval, the estimator's R², CPU time."""
    by_setting = runs(load)
    rows = []
    for setting, label in LABELS.items():
        mine = by_setting.get(setting, {})
        if not mine:
            continue
        finished = {s: r for s, r in sorted(mine.items()) if r["outcome"] == "finished"}
        per_seed = []
        for r in finished.values():
            diff = np.subtract(r["episode_returns"], r["random_returns"])
            mean, se = mean_se(diff)
            per_seed.append(f"{fmt(mean, signed=True)} ± {fmt_se(se, mean)}")
        g = gains(mine)
        if len(g) > 1:
            low, high = t_interval(g)
            word = verdict(g)
            word = {"ahead": "ahead of random", "behind": "behind random"}.get(word, word)
            interval = f"[{fmt(low, signed=True)}, {fmt(high, signed=True)}], {word}"
            mean, se = mean_se(g)
            over_seeds = f"{fmt(mean, signed=True)} ± {fmt_se(se, mean)}"
        else:
            interval, over_seeds = "", fmt(g[0], signed=True) if g else ""
        r2 = [r["estimator_r2"] for r in finished.values()]
        cpu = float(np.median([r["cpu_seconds"] for r in mine.values()])) / 60
        rows.append([
            label, f"{len(finished)}/{len(mine)}", ", ".join(per_seed), over_seeds, interval,
            fmt_mean_se(r2) if len(r2) > 1 else (fmt(r2[0]) if r2 else ""), f"{cpu:.1f}",
        ])  # fmt: skip
    header = ["setting", "seeds finished", "gain over random, per seed (± SE over episodes)", "mean ± SE over seeds",
              "95 % interval (t, n − 1 d.f.)", "estimator R², mean ± SE", "CPU-minutes per run (median)"]  # fmt: skip
    return markdown(header, rows)


def scale_paired(load: Load, markdown: Markdown) -> str:
    """:data:`COMPARISONS`, paired per training seed on the shared evaluation episodes."""
    by_setting = runs(load)
    rows = []
    for a, b, label in COMPARISONS:
        ra, rb = by_setting.get(a, {}), by_setting.get(b, {})
        seeds = sorted(s for s in set(ra) & set(rb) if ra[s]["outcome"] == rb[s]["outcome"] == "finished")
        if not seeds:
            continue
        diffs = [float(np.mean(np.subtract(ra[s]["episode_returns"], rb[s]["episode_returns"]))) for s in seeds]
        sa, sb = [ra[s]["trained_mean"] for s in seeds], [rb[s]["trained_mean"] for s in seeds]
        rows.append([label, str(len(seeds)), *difference_cells(diffs, sa, sb)])
    header = ["A − B (paired)", "seeds", "per training seed", "mean ± SE over seeds", "95 % interval (t, n − 1 d.f.)",
              "P(A > B)"]  # fmt: skip
    return markdown(header, rows)
