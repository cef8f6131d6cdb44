"""The CityLearn Challenge 2022 datasets shipped with :mod:`sb3_deco_envs.citylearn`, and their time windows.

The data lie in ``sb3_deco_envs/data/citylearn`` (their licence and origin in its ``README.md``): one year of
hourly data, 8,760 rows, starting at midnight, for 17 buildings; the two schemas name 5 of them
(``citylearn_challenge_2022_phase_1``) or all 17 (``citylearn_challenge_2022_phase_all``). The CSV files are
gzipped, which pandas reads directly, and the schemas name them so: CityLearn never downloads anything.

**Windows.** A window is a run of whole days, rows ``[24 d, 24 (d + days) - 1]``. The evaluation period is the
last ``eval_days`` days of the year, fixed; the training windows are the ``episode_days``-day runs that end
before it, so no training episode ever sees an hour of the evaluation period.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

#: The folder of the shipped data (package data of ``sb3_deco_envs``).
DATA_DIR = Path(__file__).resolve().parent / "data" / "citylearn"
#: The shipped datasets: name -> number of buildings.
DATASETS: dict[str, int] = {"citylearn_challenge_2022_phase_1": 5, "citylearn_challenge_2022_phase_all": 17}
HOURS_PER_DAY = 24
#: Rows (hours) in the shipped data.
YEAR_HOURS = 8760
YEAR_DAYS = YEAR_HOURS // HOURS_PER_DAY
SPLITS = ("train", "eval")


def load_schema(dataset: str) -> dict[str, Any]:
    """
    :param dataset: one of :data:`DATASETS`
    :return: its CityLearn schema, with ``root_directory`` set to the shipped data (CityLearn then reads only
        local files)
    :raises ValueError: for a dataset that is not shipped
    """
    if dataset not in DATASETS:
        raise ValueError(f"dataset must be one of {sorted(DATASETS)}, got {dataset!r}")
    schema: dict[str, Any] = json.loads((DATA_DIR / f"{dataset}.json").read_text())
    schema["root_directory"] = str(DATA_DIR)
    return schema


def check_days(episode_days: int, eval_days: int) -> None:
    """:raises ValueError: unless both are >= 1 and a training window fits before the evaluation period"""
    if int(episode_days) < 1 or int(eval_days) < 1 or int(episode_days) + int(eval_days) > YEAR_DAYS:
        raise ValueError(
            f"episode_days and eval_days must be >= 1 with episode_days + eval_days <= {YEAR_DAYS}, got "
            f"{episode_days} and {eval_days}"
        )


def eval_window(eval_days: int) -> tuple[int, int]:
    """:return: the first and last row of the evaluation period, the last ``eval_days`` days of the year"""
    return YEAR_HOURS - HOURS_PER_DAY * int(eval_days), YEAR_HOURS - 1


def train_start_days(episode_days: int, eval_days: int) -> range:
    """:return: the days a training window may start on (it then ends before the evaluation period)"""
    check_days(episode_days, eval_days)
    return range(0, YEAR_DAYS - int(eval_days) - int(episode_days) + 1)


def day_window(start_day: int, days: int) -> tuple[int, int]:
    """:return: the first and last row of the ``days`` days that start on day ``start_day``"""
    return HOURS_PER_DAY * int(start_day), HOURS_PER_DAY * (int(start_day) + int(days)) - 1


def draw_window(rng: np.random.Generator, split: str, episode_days: int, eval_days: int) -> tuple[int, int]:
    """
    :param rng: the generator that draws a training window (unused for ``"eval"``)
    :param split: ``"train"`` (a window drawn uniformly over :func:`train_start_days`) or ``"eval"`` (the fixed
        evaluation period)
    :param episode_days: days per training window
    :param eval_days: days of the evaluation period
    :return: the window's first and last row
    """
    if split == "eval":
        return eval_window(eval_days)
    starts = train_start_days(episode_days, eval_days)
    return day_window(int(rng.integers(len(starts))), episode_days)
