"""A learner's own torch and numpy random streams, swapped in around what it draws.

With its own streams, what an agent draws (action sampling, minibatch order, the estimator's shuffles) no longer
depends on what other agents or the user draw, which is what lets a team split over processes repeat the
in-process run. It is apart from the learning code, which only runs inside :func:`random_streams`; the state is
kept on the learner as ``_rng_streams`` (not saved in its zip; the team's checkpoints write it separately).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th

if TYPE_CHECKING:
    from sb3_deco.common.agent.learner import Learner


def own_random_streams(model: Learner, state: tuple[th.Tensor, dict[str, Any]] | None = None) -> None:
    """
    Give this agent its own torch and numpy random streams: from then on, what it draws inside
    :meth:`random_streams` (action sampling, minibatch order, the estimator's shuffles) no longer depends on
    what other agents or the user draw. That is what lets a team split over processes repeat the in-process
    run, whatever the agents' order or placement (within 1e-5 where both train agent by agent).

    :param state: the streams' state, as :attr:`random_state` returns it; by default the global streams' state
        now (right after construction, which seeds them with this agent's seed, that is a function of the seed
        alone)
    """
    # The legacy global numpy stream is the one SB3 draws minibatch orders from, so it is what is swapped.
    if state is None:
        state = (th.random.get_rng_state(), dict(np.random.get_state(legacy=False)))  # type: ignore[arg-type]  # noqa: NPY002
    model._rng_streams = (state[0].clone(), dict(state[1]))


@contextmanager
def random_streams(model: Learner) -> Iterator[None]:
    """Run the block on this agent's own streams (if it has them), and put the global ones back after."""
    if model._rng_streams is None:
        yield
        return
    outer = th.random.get_rng_state(), np.random.get_state()  # noqa: NPY002
    th.random.set_rng_state(model._rng_streams[0])
    np.random.set_state(model._rng_streams[1])  # type: ignore[arg-type]  # noqa: NPY002
    try:
        yield
    finally:
        model._rng_streams = (th.random.get_rng_state(), dict(np.random.get_state(legacy=False)))  # type: ignore[arg-type]  # noqa: NPY002
        th.random.set_rng_state(outer[0])
        np.random.set_state(outer[1])  # noqa: NPY002
