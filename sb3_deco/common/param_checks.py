"""Range checks of the numbers a user gives a learner or a team, made before anything is built or trained.

Each check raises ``ValueError`` with one line that names the parameter, the range it must be in and the value
given. The learner's constructor (:func:`check_learner_numbers`), the team's options (:func:`check_team_numbers`),
``learn`` (:func:`check_total_timesteps`) and the evaluations (:func:`check_n_episodes`) call them, so a bad value
fails where it is passed, not in the middle of a rollout.

Learning rates and epochs may be 0 (a frozen network or no update, which the studies and tests use to switch a
part off), gradient norms ``inf`` (no clipping); every other step size and count must be in its range. A
``batch_size`` that does not divide the rollout ``n_steps * n_envs`` (larger than it included) trains on a
truncated minibatch: that is warned about, as SB3's PPO does, not refused.
"""

from __future__ import annotations

import math
import warnings
from numbers import Integral, Real
from typing import Any


def _is_int(value: Any) -> bool:
    return isinstance(value, Integral) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, Real) and not isinstance(value, bool) and math.isfinite(float(value))


def check_int(name: str, value: Any, low: int) -> int:
    """
    :param name: the parameter's name (for the message)
    :param value: its value
    :param low: the smallest value accepted
    :return: ``value`` as an int
    :raises ValueError: unless ``value`` is an integer ``>= low`` (``True`` and ``2.0`` are refused, not converted)
    """
    if not _is_int(value) or int(value) < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(value)


def check_number(
    name: str, value: Any, low: float, high: float = math.inf, low_open: bool = False, allow_inf: bool = False
) -> float:
    """
    :param name: the parameter's name
    :param value: its value
    :param low: the lower bound
    :param high: the upper bound (included)
    :param low_open: exclude ``low`` itself
    :param allow_inf: accept ``inf`` too (a gradient norm that never clips)
    :return: ``value`` as a float
    :raises ValueError: unless ``value`` is a finite number (or ``inf``, with ``allow_inf``) in the range
    """
    infinite = allow_inf and isinstance(value, Real) and float(value) == math.inf
    number = float(value) if _is_number(value) or infinite else math.nan
    if not ((number > low if low_open else number >= low) and number <= high):
        if high == math.inf:
            where = f"{'>' if low_open else '>='} {low:g}"
        else:
            where = f"in {'(' if low_open else '['}{low:g}, {high:g}]"
        raise ValueError(f"{name} must be a number {where}, got {value!r}")
    return float(value)


def check_rate(name: str, value: Any, low_open: bool = False, optional: bool = False) -> None:
    """
    A step size: a number, or a schedule (SB3's function of the progress remaining, or a
    :class:`~sb3_deco.common.schedules.StepDecay`), which is checked at its start (progress remaining 1).

    :param name: the parameter's name
    :param value: the rate
    :param low_open: refuse 0 too
    :param optional: None is accepted (the parameter then takes another's value, or switches off)
    :raises ValueError: for a negative (or, with ``low_open``, zero) rate or one that is not a number
    """
    if value is None and optional:
        return
    if callable(value):
        try:
            start = value(1.0)
        except Exception as exc:  # a user's schedule may raise anything: say which parameter it was
            raise ValueError(f"{name}: the schedule failed at progress 1 ({type(exc).__name__}: {exc})") from exc
        check_number(f"{name} (a schedule, at progress 1)", start, 0.0, low_open=low_open)
        return
    check_number(name, value, 0.0, low_open=low_open)


def check_learner_numbers(params: dict[str, Any]) -> None:
    """
    :param params: a Deco learner's constructor arguments by name (those absent are not checked)
    :raises ValueError: naming the first argument out of its range
    """
    for name in ("learning_rate", "critic_learning_rate"):
        if name in params:
            check_rate(name, params[name], optional=name == "critic_learning_rate")
    if params.get("clip_range") is not None:
        check_rate("clip_range", params["clip_range"], low_open=True)
    if params.get("target_kl") is not None:  # None: no KL early stop
        check_number("target_kl", params["target_kl"], 0.0, low_open=True)
    ranges: dict[str, tuple[float, float, bool]] = {
        "gamma": (0.0, 1.0, True),
        "gae_lambda": (0.0, 1.0, False),
        "ent_coef": (0.0, math.inf, False),
        "vf_coef": (0.0, math.inf, False),
    }
    for name, (low, high, low_open) in ranges.items():
        if name in params:
            check_number(name, params[name], low, high, low_open)
    if "max_grad_norm" in params:  # inf: never clip
        check_number("max_grad_norm", params["max_grad_norm"], 0.0, low_open=True, allow_inf=True)
    lows = {
        "n_steps": 1,
        "batch_size": 1,
        "n_epochs": 0,  # 0: no update, a fixed policy (the tests of rollouts and of μ use it)
        "n_baseline_samples": 1,
        "critic_epochs": 0,
    }
    for name, low in lows.items():
        if name in params:
            check_int(name, params[name], low)


def warn_truncated_minibatch(batch_size: int, n_steps: int, n_envs: int, owner: str) -> None:
    """
    Warn, as SB3's PPO does, when the rollout does not split into whole minibatches of ``batch_size``.

    :param batch_size: the minibatch size
    :param n_steps: steps per env copy in a rollout
    :param n_envs: env copies
    :param owner: the learner's class name (for the message)
    """
    rollout = n_steps * n_envs
    if batch_size > rollout:
        warnings.warn(
            f"{owner}: batch_size={batch_size} is larger than the rollout (n_steps * n_envs = {n_steps} * {n_envs} "
            f"= {rollout}): every update step uses the whole rollout; pass batch_size <= {rollout}, or more "
            "n_steps or n_envs",
            UserWarning,
            stacklevel=3,
        )
    elif rollout % batch_size:
        warnings.warn(
            f"{owner}: batch_size={batch_size} does not divide the rollout (n_steps * n_envs = {rollout}): each "
            f"epoch ends with a truncated minibatch of {rollout % batch_size}; pick a batch_size that divides "
            f"{rollout}",
            UserWarning,
            stacklevel=3,
        )


def check_team_numbers(env_workers: Any, torch_threads: Any, memory_limit: Any) -> None:
    """
    :param env_workers: worker processes (0: none)
    :param torch_threads: torch's thread count in ``learn`` (None: torch's own)
    :param memory_limit: GiB the learners may hold (None: unchecked)
    :raises ValueError: naming the first option out of its range
    """
    check_int("env_workers", env_workers, 0)
    if torch_threads is not None:
        check_int("torch_threads", torch_threads, 1)
    if memory_limit is not None:
        check_number("memory_limit", memory_limit, 0.0, low_open=True)


def check_total_timesteps(total_timesteps: Any) -> int:
    """
    :return: ``total_timesteps`` as an int (a whole float such as ``1e5`` is accepted, as SB3's ``learn`` takes it)
    :raises ValueError: unless it is a whole number >= 1
    """
    whole = _is_number(total_timesteps) and float(total_timesteps).is_integer()
    if not whole or total_timesteps < 1:
        raise ValueError(f"total_timesteps must be an integer >= 1 (joint env steps to train), got {total_timesteps!r}")
    return int(total_timesteps)


def check_n_episodes(n_episodes: Any) -> int:
    """:return: ``n_episodes`` as an int :raises ValueError: unless it is an integer >= 1"""
    if not _is_int(n_episodes) or int(n_episodes) < 1:
        raise ValueError(f"n_episodes must be an integer >= 1 (episodes to evaluate), got {n_episodes!r}")
    return int(n_episodes)
