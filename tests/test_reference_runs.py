"""Short seeded runs give the summaries stored in ``tests/data/reference_runs.json``, bit for bit.

The configurations and the summary are those of ``tests/data/make_reference_runs.py`` (the policy's and every saved
parameter's digest, the consensus vector, ``μ``, reward estimates, logged values, random states and evaluation
returns). A refactor of the learner must keep them all: a float read back from JSON is the float written
(``repr`` round-trips), so the comparison is ``==``, not a tolerance.

What the equality assumes: the torch build the file was made with (``torch`` in the file; another build, or its
MKL, may round differently), one thread, and the pinned environment of ``make_reference_runs.PINNED_ENV`` (MKL's
reproducible mode, ATen's scalar kernels), which each rerun gets in a fresh interpreter. With it, one CPU gives the
same bits whatever code MKL is held to (AVX2, SSE4.2), but an Intel AVX-512 CPU and an AVX2 one (an AMD CPU with
AVX-512 among them) still differ in the last bits of the trained policies (every logged value, estimate and return
agrees): each CPU class has its own file (``make_reference_runs.REFERENCE_FILES``, ``cpu_class``), made from one
commit, and a CPU of a class without one skips.

Each rerun costs an interpreter start and a few seconds of training: the whole set is ``slow``; two (stacked Q-Deco
on Spread and the linear experiment) run by default, in one interpreter.
"""

from __future__ import annotations

import json
from typing import Any

import pytest
import torch as th

from tests.data.make_reference_runs import CONFIGS, REFERENCE_FILE, cpu_class, run_pinned

#: Run by default: the stacked Q-Deco update on Spread and the batched linear team.
FAST = ["spread_qdeco", "linear_qdeco"]
#: Logged values a refactor may add; those stored must keep their values.
OPEN_KEYS = ("metrics",)


@pytest.fixture(scope="module")
def stored() -> dict[str, Any]:
    if REFERENCE_FILE is None:
        pytest.skip(f"no reference runs were made on this CPU class ({cpu_class()!r})")
    with open(REFERENCE_FILE) as f:
        record = json.load(f)
    if record.get("cpu_class", "avx512") != cpu_class():
        pytest.skip(f"{REFERENCE_FILE} was made on a {record.get('cpu_class')!r} CPU, this is {cpu_class()!r}")
    if record["torch"] != th.__version__:
        pytest.skip(f"reference runs were made with torch {record['torch']}, this is {th.__version__}")
    return record["runs"]


def differences(new: Any, old: Any, path: str = "") -> list[str]:
    """:return: one line per field where ``new`` differs from ``old`` (``==``), named by its dotted path"""
    if isinstance(new, dict) and isinstance(old, dict):
        lines = []
        for key in sorted(set(old) | set(new)):
            where = f"{path}.{key}" if path else key
            if key not in new:
                lines.append(f"{where}: missing (stored {old[key]!r})")
            elif key not in old:
                if path.split(".")[-1] not in OPEN_KEYS:
                    lines.append(f"{where}: not in the stored summary (got {new[key]!r})")
            else:
                lines += differences(new[key], old[key], where)
        return lines
    return [] if new == old else [f"{path}: {new!r} != stored {old!r}"]


def check(names: list[str], stored: dict[str, Any]) -> None:
    summaries = run_pinned(names)
    report = [f"{name}: {line}" for name in names for line in differences(summaries[name], stored[name])]
    assert not report, f"{len(report)} field(s) differ from {REFERENCE_FILE}:\n" + "\n".join(report[:40])


def test_differences_name_the_field_that_changed():
    old = {"agents": {"agent_0": {"mu": 0.5, "policy": "ab"}}, "metrics": {"a": 1.0}}
    new = {"agents": {"agent_0": {"mu": 0.5000000000000001, "policy": "ab"}}, "metrics": {"a": 1.0, "b": 2.0}}
    assert differences(new, old) == ["agents.agent_0.mu: 0.5000000000000001 != stored 0.5"]
    assert differences({"metrics": {}}, {"metrics": {"a": 1.0}}) == ["metrics.a: missing (stored 1.0)"]


def test_reference_file_covers_every_configuration(stored):
    assert sorted(stored) == sorted(CONFIGS)


def test_fast_reference_runs_are_unchanged(stored):
    check(FAST, stored)


@pytest.mark.slow
@pytest.mark.parametrize("name", [n for n in CONFIGS if n not in FAST])
def test_reference_run_is_unchanged(name, stored):
    check([name], stored)
