"""Fixed battery controllers for :mod:`sb3_deco_envs.citylearn`: the references a learned district is compared with.

Each controller acts per building on the env's own (scaled) observations, so it serves both as a whole-district
policy (``controller(observations) -> actions``, what :func:`sb3_deco.common.team.evaluation.run_episodes` calls) and,
through :meth:`~BatteryRule.agent_policy`, as one building's entry in ``DecoTeam(fixed_policies=...)``, which
passes a batch of that building's observations.

- :func:`no_control`: every battery idle (action 0), the baseline CityLearn's KPIs divide by.
- :class:`CityLearnRBC`: the hour-of-use action map of one of CityLearn's own rule-based controllers,
  ``citylearn.agents.rbc.BasicBatteryRBC`` by default (CityLearn 3.0.2: charge 11 % of the capacity an hour in
  CityLearn's hours 6 to 14, discharge 6.7 % in the others; an hour ends at the time it names).
- :class:`SolarPeakRule`: a hand rule, written here: charge with the building's own solar surplus, and in the
  evening peak discharge what covers its own net load; otherwise idle.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from sb3_deco_envs.citylearn import CityLearnDistrict

#: An agent's policy for ``fixed_policies``: a batch of its observations to a batch of its actions.
AgentPolicy = Callable[[np.ndarray], np.ndarray]


def no_control(observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """:return: a zero action (battery idle) for every building in ``observations``"""
    return {agent: np.zeros(1, np.float32) for agent in observations}


class BatteryRule:
    """
    Base class of the rules: the raw value of any observation of any building, from the env's scaled one.

    :param env: the district the rule controls (its observation names and bounds, its batteries)
    """

    def __init__(self, env: CityLearnDistrict) -> None:
        self.agents = list(env.possible_agents)
        self._names = env.observation_names
        self._low = [np.asarray(s.low, np.float64) for s in env.citylearn_env.observation_space]
        self._high = [np.asarray(s.high, np.float64) for s in env.citylearn_env.observation_space]
        self.capacity = np.array([b.electrical_storage.capacity for b in env.citylearn_env.buildings], np.float64)

    def raw(self, index: int, obs: np.ndarray, name: str) -> np.ndarray:
        """:return: building ``index``'s observation ``name`` in CityLearn's units, per row of a batch ``obs``"""
        k = self._names[index].index(name)
        return self._low[index][k] + np.asarray(obs, np.float64)[..., k] * (self._high[index][k] - self._low[index][k])

    def battery(self, index: int, obs: np.ndarray) -> np.ndarray:
        """:return: building ``index``'s battery action for each row of ``obs`` (to override)"""
        raise NotImplementedError

    def agent_policy(self, agent: str) -> AgentPolicy:
        """:return: ``agent``'s policy for ``DecoTeam(fixed_policies=...)``: ``(n, obs_dim)`` to ``(n, 1)``"""
        index = self.agents.index(agent)
        return lambda obs: self.battery(index, np.atleast_2d(obs)).reshape(-1, 1).astype(np.float32)

    def __call__(self, observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """:return: every building's action on one step's observations"""
        return {
            a: self.battery(self.agents.index(a), o[None])[0].reshape(1).astype(np.float32)
            for a, o in observations.items()
        }


class CityLearnRBC(BatteryRule):
    """
    The battery actions of one of CityLearn's hour-of-use rule-based controllers, read from its action map.

    :param env: the district
    :param controller: a ``citylearn.agents.rbc`` class with an ``electrical_storage`` action map (None:
        ``BasicBatteryRBC``)
    """

    def __init__(self, env: CityLearnDistrict, controller: type | None = None) -> None:
        super().__init__(env)
        if controller is None:
            from citylearn.agents.rbc import BasicBatteryRBC

            controller = BasicBatteryRBC
        self.controller_name = f"{controller.__module__}.{controller.__name__}"
        maps = controller(env.citylearn_env).action_map
        # hour (1-24, CityLearn's coding) -> action, per building; a list covers hours 0-24 for safety.
        self._table = [
            np.array([m["electrical_storage"].get(h, m["electrical_storage"].get(h % 24 or 24)) for h in range(25)])
            for m in maps
        ]

    def battery(self, index: int, obs: np.ndarray) -> np.ndarray:
        hour = np.clip(np.rint(self.raw(index, obs, "hour")).astype(int), 0, 24)
        return self._table[index][hour]


class SolarPeakRule(BatteryRule):
    """
    Charge with the solar surplus, discharge at the evening peak.

    In an hour where the building's solar generation ``g`` exceeds its non-shiftable load ``l``, the battery takes
    the surplus, ``a = min((g - l) / capacity, 1)``; in the evening peak (``peak_hours``, CityLearn's hours 1-24,
    hour ``h`` ending at ``h``:00) it gives what covers the net load, ``a = -min((l - g) / capacity, 1)``; else it is
    idle. Both use the hour's own observed load and generation (CityLearn's data give them at the step).

    :param env: the district
    :param peak_hours: the first and last hour of the evening peak (inclusive)
    """

    def __init__(self, env: CityLearnDistrict, peak_hours: tuple[int, int] = (17, 22)) -> None:
        super().__init__(env)
        if not 1 <= peak_hours[0] <= peak_hours[1] <= 24:
            raise ValueError(f"peak_hours must be two hours with 1 <= first <= last <= 24, got {peak_hours}")
        self.peak_hours = (int(peak_hours[0]), int(peak_hours[1]))

    def battery(self, index: int, obs: np.ndarray) -> np.ndarray:
        surplus = self.raw(index, obs, "solar_generation") - self.raw(index, obs, "non_shiftable_load")
        hour = np.rint(self.raw(index, obs, "hour"))
        peak = (hour >= self.peak_hours[0]) & (hour <= self.peak_hours[1])
        share = np.minimum(np.abs(surplus) / self.capacity[index], 1.0)
        return np.where(surplus > 0, share, np.where(peak, -share, 0.0))


def references(env: CityLearnDistrict) -> dict[str, Any]:
    """:return: the reference controllers by name, each a whole-district policy for ``env``"""
    return {"no control": no_control, "CityLearn RBC": CityLearnRBC(env), "solar-and-peak rule": SolarPeakRule(env)}
