"""Non-learning reference controllers for :class:`sb3_deco_envs.sumo.SumoParallelEnv`, and evaluation on trip
statistics.

- **Fixed time**: the network's own signal programmes, run by SUMO itself (sumo-rl's ``fixed_ts=True``: the
  programme in the ``.net.xml`` is left in place and the agents' actions are ignored); :func:`fixed_time_env`
  builds such an env and :class:`FixedTimePolicy` supplies the (ignored) actions.
- **Max pressure** (Varaiya, "Max pressure control of a network of signalized junctions", Transportation
  Research C 36, 2013; RESCO's ``MAXPRESSURE`` baseline): each signal picks the green phase whose green
  movements have the largest total pressure, the queue (halting vehicles) on a movement's incoming lane minus the
  queue on its outgoing lane. The minimum green time is the env's: sumo-rl keeps a phase until it has been green
  for ``min_green`` seconds (after ``yellow_time``), whatever any policy asks.

Both are policies in :func:`sb3_deco.common.team.evaluation.run_episodes`'s form (observations -> actions), so a
script runs them, and a trained team, through the same env and :func:`evaluate_trips`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from sb3_deco.common.team.evaluation import EpisodeStats, run_episodes
from sb3_deco_envs.sumo import TRIP_KEYS, SumoParallelEnv, resco_env


def fixed_time_env(name: str, **kwargs: Any) -> SumoParallelEnv:
    """:return: RESCO network ``name`` (:func:`sb3_deco_envs.sumo.resco_env`) running its own fixed signal programmes"""
    return resco_env(name, fixed_ts=True, **kwargs)


class FixedTimePolicy:
    """
    The actions for an env with ``fixed_ts=True`` (phase 0 for every signal; SUMO's programme decides).

    :param env: the env, which must run its own programmes
    """

    def __init__(self, env: SumoParallelEnv):
        if not env.fixed_ts:
            raise ValueError("FixedTimePolicy needs an env built with fixed_ts=True (see fixed_time_env)")

    def __call__(self, observations: dict[str, Any]) -> dict[str, int]:
        return {agent: 0 for agent in observations}


class MaxPressurePolicy:
    """
    Max-pressure control: for every signal, the green phase with the largest pressure; on a tie, the current
    phase is kept (an empty network does not cycle its signals).

    :param env: the env whose running simulation is read (queues and the signals' green movements)
    """

    def __init__(self, env: SumoParallelEnv):
        if env.fixed_ts:
            raise ValueError("MaxPressurePolicy chooses phases; build the env with fixed_ts=False")
        self.env = env
        self._movements: dict[str, list[list[tuple[str, str]]]] = {}

    def movements(self, agent: str) -> list[list[tuple[str, str]]]:
        """:return: per green phase of ``agent`` (sumo-rl's action order), its green (incoming, outgoing) lanes"""
        if agent not in self._movements:
            sumo_env = self.env.sumo_env
            signal = sumo_env.traffic_signals[agent]
            links = sumo_env.sumo.trafficlight.getControlledLinks(agent)
            phases = []
            for phase in signal.green_phases:
                green = {
                    (link[0], link[1])
                    for k, state in enumerate(phase.state)
                    if state in "Gg" and k < len(links)
                    for link in links[k]
                }
                phases.append(sorted(green))
            self._movements[agent] = phases  # the network's phases do not change between episodes
        return self._movements[agent]

    def pressures(self, agent: str) -> np.ndarray:
        """:return: the pressure of each green phase of ``agent`` now"""
        lane = self.env.sumo_env.sumo.lane
        queue: dict[str, int] = {}

        def halting(name: str) -> int:
            if name not in queue:
                queue[name] = lane.getLastStepHaltingNumber(name)
            return queue[name]

        return np.array([sum(halting(i) - halting(o) for i, o in moves) for moves in self.movements(agent)], float)

    def __call__(self, observations: dict[str, Any]) -> dict[str, int]:
        actions = {}
        for agent in observations:
            pressure = self.pressures(agent)
            current = int(self.env.sumo_env.traffic_signals[agent].green_phase)
            best = int(np.argmax(pressure))
            actions[agent] = current if pressure[current] >= pressure[best] else best
        return actions


def evaluate_trips(
    env: SumoParallelEnv,
    act: Callable[[dict[str, Any]], dict[str, Any]],
    n_episodes: int,
    seed: int | None = None,
) -> EpisodeStats:
    """
    Whole episodes of ``act`` in ``env``: team return ``Σ_t r̄_t`` and SUMO's trip statistics.

    :param env: the env (episode ``k`` is reset with ``seed + k``)
    :param act: observations -> actions (a reference policy, or ``lambda o: team.predict(o, deterministic=True)[0]``)
    :param n_episodes: number of episodes
    :param seed: the first episode's seed
    :return: per-episode statistics; ``info_final[key]`` holds :data:`sb3_deco_envs.sumo.TRIP_KEYS`
    """
    return run_episodes(env, act, n_episodes, seed, info_keys=TRIP_KEYS)


def trip_summary(stats: EpisodeStats) -> dict[str, float]:
    """:return: mean and standard error over episodes of the team return and of each trip statistic"""
    columns = {"return": stats.returns, **{k: stats.info_final[k] for k in TRIP_KEYS if k in stats.info_final}}
    out: dict[str, float] = {}
    for name, values in columns.items():
        values = np.asarray(values, dtype=np.float64)
        out[f"{name}_mean"] = float(values.mean())
        out[f"{name}_se"] = float(values.std(ddof=1) / np.sqrt(len(values))) if len(values) > 1 else float("nan")
    return out
