"""The named error a Deco learner raises when its parameters stop being finite, and the check that raises it.

Both the reward estimator's fit (:mod:`~sb3_deco.common.estimation.estimator`) and the actor-critic update
(:mod:`~sb3_deco.common.agent.update`) check their model after each step, so the check is apart from either;
:class:`TrainingDivergedError` and :data:`DIVERGENCE_ADVICE` are importable from ``base_algorithm`` as before.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch as th
from torch import nn

if TYPE_CHECKING:
    from sb3_deco.common.agent.learner import Learner


class TrainingDivergedError(FloatingPointError):
    """A model's parameters became NaN or infinite; the message names the agent, the model and what to change."""


#: What to change when a model diverges, by model.
DIVERGENCE_ADVICE = {
    "reward estimator": (
        "its SGD step is too large for this reward and input scale: lower the estimator's learning_rate, or fit it "
        "with Adam (estimator=EstimatorConfig(optimizer_class=torch.optim.Adam, learning_rate=1e-3)), or scale the "
        "rewards and observations (normalize=True), or lower the estimator's max_grad_norm"
    ),
    "policy": (
        "lower learning_rate or critic_learning_rate, keep max_grad_norm finite, or scale the rewards and "
        "observations (normalize=True; rewards of magnitude ~1 per step suit the defaults)"
    ),
}


def check_finite(model: Learner, module: nn.Module, kind: str, where: str) -> None:
    """
    Stop with a named error as soon as a model's parameters stop being finite, instead of a torch error about
    invalid distribution parameters several calls later.

    :param module: the model to check
    :param kind: a key of :data:`DIVERGENCE_ADVICE`
    :param where: which model, and at which step of the rollout
    :raises TrainingDivergedError: if a parameter is NaN or infinite
    """
    bad = [name for name, p in module.named_parameters() if not bool(th.isfinite(p).all())]
    if bad:
        advice = DIVERGENCE_ADVICE[kind]
        raise TrainingDivergedError(
            f"{model.agent_name}'s {kind} diverged ({where}, step {model.num_timesteps}): non-finite "
            f"parameters {bad[:3]}{' ...' if len(bad) > 3 else ''}. {advice[0].upper()}{advice[1:]}"
        )
