"""District energy on CityLearn: one agent per building, as a PettingZoo ``ParallelEnv``.

A wrapper of ``citylearn.citylearn.CityLearnEnv(schema, central_agent=False)`` (Vázquez-Canteli et al.,
CityLearn, BuildSys 2019; the CityLearn Challenge 2022) on the datasets shipped in
:mod:`sb3_deco_envs.citylearn_data`: the 2022 Challenge's district of 5 buildings (default) or of 17, each with
a battery and solar panels, one year of hourly load, weather, price and carbon-intensity data. Agents are
``building_0``, ``building_1``, ... in the schema's order.

**Episodes.** ``split="train"``: each :meth:`~CityLearnDistrict.reset` draws a window of ``episode_days`` whole
days (14) uniformly among those that end before the evaluation period, from the env's generator, which
``reset(seed=...)`` seeds. ``split="eval"``: every episode is the held-out evaluation period, the last
``eval_days`` days of the year (28), never drawn in training. A window of ``d`` days has ``24 d - 1`` steps
(its last hour is CityLearn's final observation); it ends in a truncation (a time limit, not a terminal
state: the critics bootstrap).

**Observations** are CityLearn's per-building observations (28 on these schemas: calendar, weather and its
forecasts, carbon intensity, price and its forecasts, and the building's own load, solar generation, battery
state of charge and net consumption), scaled to ``[0, 1]`` by CityLearn's own observation-space bounds
(which it derives from the data) and clipped there, as ``Box(0, 1)`` float32. :meth:`~CityLearnDistrict.state`,
for the critics, is the district's view: the shared features once, then every building's own features.

**Actions** are CityLearn's: ``Box(-1, 1, (1,))`` per building here, the battery's charge (> 0) or discharge
(< 0) as a fraction of its capacity; a schema that enables more storage gets more dimensions.

**Rewards.** With ``e_i`` building ``i``'s net consumption in an hour (kWh, < 0 when it exports), ``p`` and
``kappa`` the hour's price and carbon intensity, its own bill is CityLearn's cost plus emissions, which count
imports only: ``b_i = (p + w kappa) max(e_i, 0)`` (``w = emission_weight``). The district's load is
``E = sum_i e_i`` and its *charge* ``D = rho |E - E_prev| + lambda max(E, 0)^2 / N`` (``rho =
ramping_price`` on the hour-to-hour change, 0 at an episode's first hour as in CityLearn's ramping; ``lambda =
load_price``: a price per kWh that rises with the district's load, which penalises peaks). The district's cost
is ``C = sum_i b_i + D`` (info ``"district_cost"``).

- ``reward="private"``: ``r_i = -b_i``. A building's battery changes only its own net consumption, so its
  reward depends only on its own actions: no externality, the aligned case.
- ``reward="coupled"``: ``r_i = -(b_i + D / N)``: every building pays its bill and an equal share of the
  district charge. The mean of the rewards is ``-C / N`` (their sum ``-C``): the team objective is the
  district's total cost. This is the case Deco was made for: one building charging at the evening peak
  raises the charge all the others pay, so its action changes the other agents' rewards, while its own
  reward carries only ``1 / N`` of the charge it causes; the team objective, the district's cost, is observed
  by no single agent, whose observation holds its own load, not the district's.

**Infos** (every agent, every step): ``"district_cost"`` (``C``), ``"district_bill"`` (``sum_i b_i``),
``"district_charge"`` (``D``), ``"district_load"`` (``E``), and the agent's own ``"own_bill"`` and
``"own_load"``; at an episode's last step also the district KPIs of CityLearn's ``evaluate()`` (:data:`KPIS`):
ratios of the controlled episode to the same episode without batteries (1.0 = no control, lower is better).

**Graph.** :func:`district_graph`: complete for up to 5 buildings; beyond, a radial feeder, the binary tree in
which building ``i`` hangs off building ``(i - 1) // 2`` (CityLearn's datasets give no feeder, so this is an
assumption, stated).
"""

from __future__ import annotations

from typing import Any

import networkx as nx
import numpy as np
from gymnasium import spaces
from gymnasium.utils import EzPickle
from pettingzoo import ParallelEnv

from sb3_deco_envs.citylearn_data import DATASETS, SPLITS, check_days, draw_window, load_schema
from sb3_deco_envs.copying import CopiesState

REWARDS = ("private", "coupled")
#: The district KPIs of CityLearn's ``evaluate()`` in the infos of an episode's last step (1.0 = no control).
KPIS = (
    "cost_total",
    "carbon_emissions_total",
    "ramping_average",
    "daily_one_minus_load_factor_average",
    "daily_peak_average",
    "all_time_peak_average",
)
#: The infos of every step (district and own quantities of the hour).
STEP_INFOS = ("district_cost", "district_bill", "district_charge", "district_load")


def district_graph(n_buildings: int, complete_up_to: int = 5) -> nx.Graph:
    """
    :param n_buildings: buildings in the district (nodes ``0..n - 1``, in agent order)
    :param complete_up_to: districts of at most this many buildings communicate all to all
    :return: the complete graph, or beyond ``complete_up_to`` the feeder tree where ``i`` is linked to
        ``(i - 1) // 2``
    """
    if int(n_buildings) < 1:
        raise ValueError(f"n_buildings must be >= 1, got {n_buildings}")
    if n_buildings <= complete_up_to:
        return nx.complete_graph(int(n_buildings))
    graph = nx.Graph()
    graph.add_nodes_from(range(int(n_buildings)))
    graph.add_edges_from((i, (i - 1) // 2) for i in range(1, int(n_buildings)))
    return graph


def env_graph(env: Any) -> nx.Graph:
    """:return: :func:`district_graph` of a :class:`CityLearnDistrict`, with its agents' names as nodes"""
    agents = list(env.possible_agents)
    return nx.relabel_nodes(district_graph(len(agents)), dict(enumerate(agents)))


class CityLearnDistrict(CopiesState, ParallelEnv, EzPickle):
    """A CityLearn district with one agent per building (see the module doc).

    :param dataset: one of :data:`sb3_deco_envs.citylearn_data.DATASETS`
    :param reward: ``"private"`` (each building's own bill) or ``"coupled"`` (its bill and a share of the
        district charge)
    :param split: ``"train"`` (drawn windows) or ``"eval"`` (the held-out period)
    :param episode_days: days per training window
    :param eval_days: days of the held-out period at the end of the year
    :param emission_weight: ``w``, the cost of a kg of CO2 in the bill
    :param ramping_price: ``rho``, the district charge per kWh of change of its load from one hour to the next
    :param load_price: ``lambda``, the district charge ``lambda max(E, 0)^2 / N``
    :param kpis: compute CityLearn's ``evaluate()`` KPIs at the end of each episode (about 0.1 s each)
    """

    metadata = {"name": "citylearn_district_v0", "render_modes": []}
    #: The numeric infos evaluation records per episode (``sb3_deco.common.team.evaluation.run_episodes``).
    info_keys = STEP_INFOS + KPIS

    def __init__(
        self,
        dataset: str = "citylearn_challenge_2022_phase_1",
        reward: str = "coupled",
        split: str = "train",
        episode_days: int = 14,
        eval_days: int = 28,
        emission_weight: float = 1.0,
        ramping_price: float = 0.25,
        load_price: float = 0.15,
        kpis: bool = True,
    ) -> None:
        if reward not in REWARDS:
            raise ValueError(f"reward must be one of {REWARDS}, got {reward!r}")
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        check_days(episode_days, eval_days)
        schema = load_schema(dataset)  # refuses an unknown dataset before CityLearn is imported
        EzPickle.__init__(
            self, dataset, reward, split, episode_days, eval_days, emission_weight, ramping_price, load_price, kpis
        )  # fmt: skip
        from citylearn.citylearn import CityLearnEnv  # imported here: the other test beds do not need it

        self.dataset, self.reward, self.split = dataset, reward, split
        self.episode_days, self.eval_days = int(episode_days), int(eval_days)
        self.emission_weight, self.ramping_price = float(emission_weight), float(ramping_price)
        self.load_price, self.kpis = float(load_price), bool(kpis)
        # offline: CityLearn raises instead of downloading anything it does not find locally.
        self._env = CityLearnEnv(schema, central_agent=False, offline=True)
        self.n_buildings = len(self._env.buildings)
        assert self.n_buildings == DATASETS[dataset]
        self.render_mode = None
        self.possible_agents = [f"building_{i}" for i in range(self.n_buildings)]
        self.agents: list[str] = []
        self.building_names = [b.name for b in self._env.buildings]
        self.observation_names: list[list[str]] = [list(names) for names in self._env.observation_names]
        self._low = [np.asarray(s.low, np.float64) for s in self._env.observation_space]
        self._range = [np.where(s.high > s.low, s.high - s.low, 1.0) for s in self._env.observation_space]
        self.observation_spaces = {
            a: spaces.Box(0.0, 1.0, (len(self.observation_names[i]),), np.float32)
            for i, a in enumerate(self.possible_agents)
        }
        self.action_spaces = {
            a: spaces.Box(np.asarray(s.low, np.float32), np.asarray(s.high, np.float32), tuple(s.shape), np.float32)
            for a, s in zip(self.possible_agents, self._env.action_space, strict=True)
        }
        shared = set(self._env.shared_observations)
        self._shared_index = [k for k, name in enumerate(self.observation_names[0]) if name in shared]
        self._own_index = [[k for k, n in enumerate(names) if n not in shared] for names in self.observation_names]
        state_dim = len(self._shared_index) + sum(len(k) for k in self._own_index)
        self.state_space = spaces.Box(0.0, 1.0, (state_dim,), np.float32)
        self.graph = env_graph(self)
        self._rng = np.random.default_rng()
        self.window: tuple[int, int] | None = None
        self._obs: list[np.ndarray] = []
        self._prev_load: float | None = None

    # ------------------------------------------------------------------ spaces and views
    def observation_space(self, agent: str) -> spaces.Space:
        """:return: the agent's observation space (the same object every call)"""
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        """:return: the agent's action space (the same object every call)"""
        return self.action_spaces[agent]

    @property
    def citylearn_env(self) -> Any:
        """The wrapped ``citylearn.citylearn.CityLearnEnv``."""
        return self._env

    def state(self) -> np.ndarray:
        """:return: the district's features: the shared ones once, then each building's own (float32)"""
        if not self._obs:
            raise RuntimeError("call reset() before state()")
        parts = [self._obs[0][self._shared_index]] + [o[k] for o, k in zip(self._obs, self._own_index, strict=True)]
        return np.concatenate(parts).astype(np.float32)

    # ------------------------------------------------------------------ API
    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        """
        :param seed: seeds the generator that draws the training windows (``None`` continues it)
        :param options: unused
        :return: observations and (empty) infos
        """
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.window = draw_window(self._rng, self.split, self.episode_days, self.eval_days)
        # One split of the year's simulation: CityLearn then runs exactly that window.
        self._env.episode_time_steps = [self.window]
        observations, _ = self._env.reset()
        self._prev_load = None
        self.agents = list(self.possible_agents)
        self._obs = self._scale(observations)
        return self._split_obs(), {a: {} for a in self.agents}

    def step(
        self, actions: dict[str, Any]
    ) -> tuple[dict[str, np.ndarray], dict[str, float], dict[str, bool], dict[str, bool], dict[str, dict[str, Any]]]:
        """
        :param actions: agent -> action (every building acts at every step)
        :return: observations, rewards, terminations, truncations, infos
        """
        if not self.agents:
            raise RuntimeError("the episode has ended: call reset() before step()")
        commands = []
        for a in self.possible_agents:
            if a not in actions:
                raise KeyError(f"no action for {a}: every building acts at every step")
            space = self.action_spaces[a]
            act = np.clip(np.asarray(actions[a], np.float64).reshape(space.shape), space.low, space.high)
            commands.append(act.tolist())
        observations, _, terminated, truncated, _ = self._env.step(commands)
        load, bill = self.hour_accounts(self._env.time_step - 1)
        district_load = float(load.sum())
        charge = self.district_charge(district_load, self._prev_load)
        self._prev_load = district_load
        own = -bill if self.reward == "private" else -(bill + charge / self.n_buildings)
        rewards = {a: float(own[i]) for i, a in enumerate(self.possible_agents)}
        district = {
            "district_cost": float(bill.sum()) + charge,
            "district_bill": float(bill.sum()),
            "district_charge": charge,
            "district_load": district_load,
        }
        done = bool(terminated or truncated)
        if done and self.kpis:
            district.update(self.district_kpis())
        infos = {
            a: {**district, "own_bill": float(bill[i]), "own_load": float(load[i])}
            for i, a in enumerate(self.possible_agents)
        }
        self._obs = self._scale(observations)
        obs = self._split_obs()
        terms = {a: False for a in self.possible_agents}
        truncs = {a: done for a in self.possible_agents}
        if done:
            self.agents = []
        return obs, rewards, terms, truncs, infos

    def close(self) -> None:
        """Nothing to release (CityLearn holds no files or processes open)."""

    # ------------------------------------------------------------------ accounts
    def hour_accounts(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        """
        :param t: an hour of the episode already simulated (0 = its first)
        :return: each building's net consumption ``e_i`` (kWh) and own bill ``b_i`` in that hour, from
            CityLearn's building-level cost and emissions (which count imports only)
        """
        buildings = self._env.buildings
        load = np.array([b.net_electricity_consumption[t] for b in buildings], np.float64)
        cost = np.array([b.net_electricity_consumption_cost[t] for b in buildings], np.float64)
        emission = np.array([b.net_electricity_consumption_emission[t] for b in buildings], np.float64)
        return load, cost + self.emission_weight * emission

    def district_charge(self, district_load: float, previous_load: float | None) -> float:
        """:return: ``D = rho |E - E_prev| + lambda max(E, 0)^2 / N`` (no ramp at an episode's first hour)"""
        ramp = 0.0 if previous_load is None else abs(district_load - previous_load)
        return self.ramping_price * ramp + self.load_price * max(district_load, 0.0) ** 2 / self.n_buildings

    def district_kpis(self) -> dict[str, float]:
        """:return: the district KPIs (:data:`KPIS`) of CityLearn's ``evaluate()`` on the episode so far"""
        table = self._env.evaluate()
        district = table[table["level"] == "district"].set_index("cost_function")["value"]
        return {key: float(district[key]) for key in KPIS}

    def _scale(self, observations: list[list[float]]) -> list[np.ndarray]:
        return [
            np.clip((np.asarray(o, np.float64) - low) / span, 0.0, 1.0).astype(np.float32)
            for o, low, span in zip(observations, self._low, self._range, strict=True)
        ]

    def _split_obs(self) -> dict[str, np.ndarray]:
        return {a: self._obs[i].copy() for i, a in enumerate(self.possible_agents)}


def parallel_env(**kwargs: Any) -> CityLearnDistrict:
    """:param kwargs: :class:`CityLearnDistrict`'s keywords. :return: the env"""
    return CityLearnDistrict(**kwargs)
