"""Step-size schedules on the step count, for the paper's online experiment (Sec. 5.1).

SB3's schedules are functions of the progress remaining, which depends on the ``total_timesteps`` of one
``learn`` call. Stochastic-approximation step sizes such as ``α_t = 1/t^0.85`` depend on the step count ``t``
instead, so they must continue where they were after a save and reload, or across several ``learn`` calls.
"""

from __future__ import annotations

import warnings
from typing import Any


class StepDecay:
    """
    ``rate_t = scale / (t + offset)^power``, where ``t ≥ 1`` counts the env steps of each env copy so far (an agent's
    ``num_timesteps / n_envs``). The paper's critic and actor step sizes are ``StepDecay(1, 0.85)`` and
    ``StepDecay(1, 0.95)``.

    Any Deco learning rate (``learning_rate``, ``critic_learning_rate``, ``estimator_learning_rate``,
    ``mu_learning_rate``) accepts one. It is saved with the model, and the step count with it.

    :param scale: the rate at ``t = 1`` when ``offset = 0``
    :param power: the decay exponent
    :param offset: ``t_0 ≥ 0``; a positive offset shrinks the first steps while keeping the tail ``scale / t^power``
    """

    def __init__(self, scale: float, power: float, offset: float = 0.0):
        if scale <= 0 or power < 0 or offset < 0:
            raise ValueError(f"StepDecay needs scale > 0, power >= 0 and offset >= 0, got {scale}, {power}, {offset}")
        self.scale = float(scale)
        self.power = float(power)
        self.offset = float(offset)

    def at(self, t: int) -> float:
        """:return: the rate at step ``t`` (steps below 1 count as 1)"""
        return self.scale / (max(int(t), 1) + self.offset) ** self.power

    def __call__(self, progress_remaining: float) -> float:
        # SB3 calls schedules with the progress remaining, e.g. to build an optimiser: give the rate at t = 1.
        return self.at(1)

    def __repr__(self) -> str:
        return f"StepDecay(scale={self.scale:g}, power={self.power:g}, offset={self.offset:g})"

    def __eq__(self, other: Any) -> bool:
        return isinstance(other, StepDecay) and (self.scale, self.power, self.offset) == (
            other.scale,
            other.power,
            other.offset,
        )

    def __hash__(self) -> int:
        return hash((self.scale, self.power, self.offset))


def rate_at(rate: float | StepDecay, t: int) -> float:
    """:return: a constant rate, or a :class:`StepDecay`'s rate at step ``t``"""
    return rate.at(t) if isinstance(rate, StepDecay) else float(rate)


class Warmup(StepDecay):
    """
    A learning rate that is 0 for the first ``steps`` steps (per env copy), then ``rate``: the actor's warm-up of the
    online linear study, while the critics, estimators and ``μ`` learn first (0 steps is the paper's listing). A
    ``StepDecay`` rate starts its schedule afresh at the end of the warm-up: step ``t`` uses ``β_{t − steps}``, so the
    first actor step reads a trained critic.

    :param rate: the rate after the warm-up: a constant or a :class:`StepDecay`
    :param steps: the warm-up's length, ``T0 ≥ 0``
    """

    def __init__(self, rate: float | StepDecay, steps: int):
        if int(steps) != steps or steps < 0:
            raise ValueError(f"Warmup steps must be an integer >= 0, got {steps!r}")
        if not isinstance(rate, StepDecay) and (callable(rate) or float(rate) < 0):
            raise ValueError(f"Warmup needs a constant rate >= 0 or a StepDecay, got {rate!r}")
        self.rate, self.steps = rate, int(steps)

    def at(self, t: int) -> float:
        """:return: 0 during the warm-up, then the rate at step ``t − steps``"""
        return 0.0 if int(t) <= self.steps else rate_at(self.rate, int(t) - self.steps)

    def __repr__(self) -> str:
        return f"Warmup({self.rate!r}, steps={self.steps})"

    def __eq__(self, other: Any) -> bool:
        return isinstance(other, Warmup) and (self.rate, self.steps) == (other.rate, other.steps)

    def __hash__(self) -> int:
        return hash((self.rate, self.steps))


def deprecated_warmup(learning_rate: Any, options: dict[str, Any], owner: str) -> Any:
    """
    :param learning_rate: the actor's ``learning_rate``
    :param options: a learner's deprecated keywords; ``actor_warmup_steps`` is taken out of it
    :param owner: the learner's class name, for the warning
    :return: the rate, in a :class:`Warmup` where ``actor_warmup_steps`` was passed
    """
    if "actor_warmup_steps" not in options:
        return learning_rate
    steps = options.pop("actor_warmup_steps")
    warnings.warn(
        f"{owner}: actor_warmup_steps= is deprecated; pass learning_rate=Warmup(rate, steps) "
        "(sb3_deco.common.schedules.Warmup)",
        DeprecationWarning,
        stacklevel=3,
    )
    return Warmup(learning_rate, steps) if steps else learning_rate
