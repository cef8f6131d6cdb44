"""The statistics every study table reports, and how its numbers are written.

A comparison of two learners is over training seeds: each seed gives one score per learner (its mean over the
evaluation episodes), and where both were evaluated on the same reset seeds the per-seed differences are paired.
Reported for a difference: its mean, its standard error over seeds, the 95 % interval of the mean (Student's t with
``n - 1`` degrees of freedom, the interval a paired t-test inverts) and the probability of improvement
``P(A > B)`` over all pairs of seeds (Agarwal et al., "Deep RL at the edge of the statistical precipice", NeurIPS
2021, Sec. 4; ties count one half). A difference is called resolved only when its interval excludes zero. With
three seeds the t interval is the mean ± 4.3 SE, so only large, consistent differences are resolved; the
stratified bootstrap of that paper needs more seeds than these studies have to be trusted in its tails.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy import stats

MINUS = "\u2212"


def mean_se(values: Sequence[float]) -> tuple[float, float]:
    """:return: the mean of ``values`` and its standard error (NaN for a single value)"""
    x = np.asarray(values, dtype=float)
    se = float(x.std(ddof=1) / math.sqrt(len(x))) if len(x) > 1 else float("nan")
    return float(x.mean()), se


def t_interval(values: Sequence[float], level: float = 0.95) -> tuple[float, float]:
    """:return: the ``level`` interval of the mean of ``values`` (Student's t, ``len(values) - 1`` d.f.)"""
    mean, se = mean_se(values)
    if len(values) < 2:
        return float("nan"), float("nan")
    half = float(stats.t.ppf(0.5 + level / 2, len(values) - 1)) * se
    return mean - half, mean + half


def probability_of_improvement(a: Sequence[float], b: Sequence[float]) -> float:
    """:return: ``P(A > B)``: the share of (seed of A, seed of B) pairs in which A scores more, ties counted half"""
    x, y = np.asarray(a, dtype=float)[:, None], np.asarray(b, dtype=float)[None, :]
    return float(np.mean((x > y) + 0.5 * (x == y)))


def verdict(values: Sequence[float], level: float = 0.95) -> str:
    """
    :return: "ahead" or "behind" where the interval of the differences ``values`` (A - B per seed) excludes zero,
        "equal on every seed" where every difference is zero, else "not resolved at N seeds"
    """
    low, high = t_interval(values, level)
    if all(v == 0 for v in values):
        return "equal on every seed"
    if low > 0:
        return "ahead"
    if high < 0:
        return "behind"
    return f"not resolved at {len(values)} seeds"


def _sign(text: str) -> str:
    return text.replace("-", MINUS)


def decimals_for(x: float) -> int:
    """:return: the decimals a value is written with: none from 1,000 on, one from 100 on, two below"""
    return 0 if abs(x) >= 1000 else 1 if abs(x) >= 100 else 2


def fmt(x: float, signed: bool = False) -> str:
    """
    A value as the tables write it (:func:`decimals_for`), with thousands separators and a typographic minus.

    :param signed: write a plus sign before positive values (for differences)
    """
    if math.isnan(x):
        return "n/a"
    digits = decimals_for(x)
    if round(x, digits) == 0:
        return "0"
    return _sign(f"{x:{'+' if signed else ''},.{digits}f}")


def fmt_se(se: float, value: float) -> str:
    """
    A standard error: two significant digits, but no finer than ``value`` is written; ``0`` when the seeds agree
    (to float rounding).
    """
    if math.isnan(se):
        return "n/a"
    if se <= 1e-9 * max(abs(value), 1.0):
        return "0"
    digits = min(1 - math.floor(math.log10(se)), decimals_for(value))
    rounded = round(se, digits)
    if rounded == 0:
        return "0" if digits == 0 else f"{10.0**-digits:.{digits}f}"
    return f"{rounded:,.{max(digits, 0)}f}"


def fmt_mean_se(values: Sequence[float]) -> str:
    """:return: ``mean ± SE`` over ``values``"""
    mean, se = mean_se(values)
    return f"{fmt(mean)} ± {fmt_se(se, mean)}"


def difference_cells(diffs: Sequence[float], a: Sequence[float], b: Sequence[float]) -> list[str]:
    """
    The cells of one comparison row: per-seed differences, mean ± SE, 95 % interval with its verdict, P(A > B).

    :param diffs: A - B per seed (paired where the evaluations share reset seeds)
    :param a: A's per-seed scores
    :param b: B's per-seed scores
    """
    mean, se = mean_se(diffs)
    low, high = t_interval(diffs)
    word = verdict(diffs)
    return [
        ", ".join(fmt(d, signed=True) for d in diffs),
        f"{fmt(mean, signed=True)} ± {fmt_se(se, mean)}",
        word if word == "equal on every seed" else f"[{fmt(low, signed=True)}, {fmt(high, signed=True)}], {word}",
        f"{probability_of_improvement(a, b):.2f}",
    ]
