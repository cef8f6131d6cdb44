"""Step-size schedules on the step count, for the paper's online experiment (Sec. 5.1).

SB3's schedules are functions of the progress remaining, which depends on the ``total_timesteps`` of one
``learn`` call. Stochastic-approximation step sizes such as ``α_t = 1/t^0.85`` depend on the step count ``t``
instead, so they must continue where they were after a save and reload, or across several ``learn`` calls.
"""

from __future__ import annotations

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
