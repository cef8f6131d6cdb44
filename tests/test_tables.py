"""The docs' results tables are what their kept run records give, and the statistics they report are right."""

from __future__ import annotations

import os
import re
import shutil

import numpy as np
import pytest
from scipy import stats

from tests.test_study_scripts import ROOT, load_example

tables = load_example("make_tables")
study_stats = load_example("study_stats")


def test_every_table_in_the_docs_is_regenerated_from_its_records_unchanged(capsys):
    assert tables.main(["--check"]) == 0, capsys.readouterr().err


def test_a_digit_changed_by_hand_in_a_table_fails_the_check(tmp_path, capsys):
    for page in tables.pages():
        os.makedirs(tmp_path / os.path.dirname(page), exist_ok=True)
        shutil.copy(os.path.join(ROOT, page), tmp_path / page)
    page = tables.pages()[0]
    text = (tmp_path / page).read_text()
    body = tables.MARKER.search(text)
    assert body is not None
    start = body.start("body")
    digit = re.compile(r"\d").search(text, start)
    assert digit is not None and digit.start() < body.end("body")
    changed = str((int(digit.group()) + 1) % 10)
    (tmp_path / page).write_text(text[: digit.start()] + changed + text[digit.end() :])
    assert tables.main(["--check"], root=str(tmp_path)) == 1
    assert "run `make tables`" in capsys.readouterr().err
    # Without --check the table is written back from its records.
    assert tables.main([], root=str(tmp_path)) == 0
    assert (tmp_path / page).read_text() == text


def test_every_registered_table_has_its_marker_and_no_marker_is_unknown():
    assert tables.missing_markers() == []
    with pytest.raises(KeyError, match="no table 'nonesuch'"):
        tables.regenerate("<!-- table: nonesuch -->\n<!-- /table -->", tables.pages()[0])


def test_the_interval_is_the_paired_t_tests_and_the_verdict_follows_it():
    diffs = [-0.82, -0.04, -0.36]
    low, high = study_stats.t_interval(diffs)
    reference = stats.ttest_1samp(diffs, 0.0).confidence_interval(0.95)
    assert (low, high) == pytest.approx((reference.low, reference.high), rel=1e-12)
    assert study_stats.verdict(diffs) == "not resolved at 3 seeds"
    assert study_stats.verdict([-5.79, -5.33, -3.61]) == "behind"
    assert study_stats.verdict([1.0, 1.2, 0.9, 1.1]) == "ahead"
    assert study_stats.verdict([0.0, 0.0, 0.0]) == "equal on every seed"


def test_probability_of_improvement_counts_pairs_of_seeds_with_ties_as_half():
    rng = np.random.default_rng(0)
    a, b = rng.integers(0, 4, size=5).astype(float), rng.integers(0, 4, size=4).astype(float)
    by_hand = sum(1.0 if x > y else 0.5 if x == y else 0.0 for x in a for y in b) / (len(a) * len(b))
    assert study_stats.probability_of_improvement(a, b) == pytest.approx(by_hand)
    assert study_stats.probability_of_improvement([-29218.0] * 3, [-29218.0, -29218.0, -16239.0]) == pytest.approx(
        1 / 3
    )


@pytest.mark.parametrize(
    ("value", "se", "text"),
    [
        (-29217.66, 0.0, "−29,218 ± 0"),
        (-96319.4, 67100.8, "−96,319 ± 67,000"),
        (0.3333, 0.3333, "0.33 ± 0.33"),
        (-389.57, 58.2, "−389.6 ± 58"),
        (2.3702, 1.9e-15, "2.37 ± 0"),
        (0.0056, 0.0056, "0.01 ± 0.01"),
    ],
)
def test_values_are_written_with_the_decimals_their_size_allows(value, se, text):
    assert f"{study_stats.fmt(value)} ± {study_stats.fmt_se(se, value)}" == text


#: The header rows of the tables that are not results (definitions, options, support lists): the only tables
#: allowed outside a generated block.
NOT_RESULTS = {
    "README.md": ["| class | critic | trained on | consensus on | from |"],
    "docs/index.md": ["| | |"],
    "docs/benchmarks.md": ["| Q-Deco | V-Deco |"],  # two learning-curve images side by side
    "docs/algorithms.md": [
        "| symbol | meaning |",
        "| class | critic | trained on | consensus on | actor's advantage |",
        "| to change | open |",
    ],
    "docs/studies/credit.md": ["| advantage | what agent *i*'s actor follows |"],
    "docs/guide/training.md": ["| option | meaning |"],
    "docs/guide/energy.md": ["| Keyword | Default | |", "| Info key | Definition (over the episode) |"],
    "docs/guide/custom_env.md": ["| | supported |"],
}


def hand_written_tables(root: str = ROOT) -> dict[str, list[str]]:
    """:return: per page, the header rows of the Markdown tables that stand outside every generated block"""
    pages = ["README.md"] + sorted(
        os.path.relpath(os.path.join(d, f), root)
        for d, _, files in os.walk(os.path.join(root, "docs"))
        if "_build" not in d
        for f in files
        if f.endswith(".md")
    )
    found: dict[str, list[str]] = {}
    for page in pages:
        with open(os.path.join(root, page)) as f:
            lines = tables.MARKER.sub("", f.read()).splitlines()
        headers = [
            line
            for line, below in zip(lines, lines[1:], strict=False)
            if line.startswith("|") and re.fullmatch(r"\|(\s*:?-+:?\s*\|)+", below)
        ]
        if headers:
            found[page] = headers
    return found


def test_every_results_table_is_generated_from_records():
    """A table outside a generated block must be one of the known non-results tables, so none drifts from data."""
    stray = {
        page: [h for h in headers if h not in NOT_RESULTS.get(page, [])]
        for page, headers in hand_written_tables().items()
    }
    assert {page: headers for page, headers in stray.items() if headers} == {}
    assert hand_written_tables() == {page: headers for page, headers in NOT_RESULTS.items()}


def test_the_spread_critic_runs_pair_only_on_the_episodes_of_the_runs_they_join():
    spread_tables = load_example("spread_tables")
    kept = {name: tables.load_record(name) for name in (spread_tables.RECORD, spread_tables.CRITIC_RECORD)}
    assert "not resolved" in spread_tables.spread_critic_paired(kept.__getitem__, tables.markdown)
    moved = {**kept[spread_tables.CRITIC_RECORD]}
    moved["runs"] = [{**run, "eval_seed": run["eval_seed"] + 1} for run in moved["runs"]]
    load = {**kept, spread_tables.CRITIC_RECORD: moved}.__getitem__
    with pytest.raises(ValueError, match="do not pair"):
        spread_tables.spread_critic_paired(load, tables.markdown)
