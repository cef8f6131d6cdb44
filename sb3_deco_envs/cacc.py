"""Cooperative adaptive cruise control (CACC): a platoon of vehicles as a PettingZoo ``ParallelEnv``.

After Chu, Chinchali & Katti, "Multi-agent reinforcement learning for networked system control", ICLR 2020
(Sec. 5 and App. C), whose code is the public repository ``cts198859/deeprl_network``. The model and every
default value below are those of that repository's ``sb3_deco_envs/cacc_env.py`` (module constants ``COLLISION_WT``,
``COLLISION_HEADWAY``, ``VDIFF``) and of the ``[ENV_CONFIG]`` sections of its ``config/config_*_catchup.ini``
and ``config/config_*_slowdown.ini`` (identical in all CACC configs): ``control_interval_sec = 0.1``,
``episode_length_sec = 60``, ``headway_min = 1``, ``headway_st = 5``, ``headway_go = 35``, ``speed_max = 30``,
``accel_max = 2.5``, ``accel_min = -2.5``, ``reward_v = 1``, ``reward_u = 0.1``, ``collision_penalty = 1000``,
``headway_target = 20``, ``speed_target = 15``, ``n_vehicle = 8``, ``batch_size = 60``. This module is written
from that description, not copied.

**Dynamics.** Vehicle ``i`` (0 is the first behind an uncontrolled leader) has headway ``h_i`` (gap to the
vehicle ahead, m), speed ``v_i`` and applied acceleration ``u_i``. Each follows the optimal-velocity model (OVM)
with the headway-to-velocity function ``V(h) = 0`` for ``h <= h_s``, ``v_max / 2 * (1 - cos(pi (h - h_s) /
(h_g - h_s)))`` for ``h_s < h < h_g`` and ``v_max`` for ``h >= h_g``; its command is ``alpha (V(h_i) - v_i) +
beta (v_{i-1} - v_i)`` (``v_{-1}`` the leader's speed). It is clipped to ``[u_min, u_max]``, the speed
``v_i + u dt`` to ``[0, v_max]``, and ``u_i`` is the acceleration actually applied. Headways integrate the
speed differences with the trapezoid rule: ``h_i' = h_i + dt/2 (v_{i-1} + v_{i-1}' - v_i - v_i')``.

**Actions.** ``Discrete(4)``: the published code's ``(alpha, beta)`` settings ``(0, 0), (0.5, 0), (0, 0.5),
(0.5, 0.5)``, from keeping the speed to the full OVM (``actions`` takes another list of pairs). An earlier
version of that code chose among 5 values of ``h_g`` instead; it is commented out in the published one.

**Rewards** (private, at the state the step reached): ``r_i = -(h_i - h*)^2 - a (v_i - v*)^2 - b u_i^2 -
5 min(h_i - 10, 0)^2``; the last term (the code's training-mode soft penalty, off in its evaluation) is dropped
with ``soft_penalty=False``. If any headway falls below ``h_min`` the platoon has *collided*: every vehicle gets
``-G`` at that step and the platoon stops evolving. What follows depends on ``on_collision``:

- ``"hold"`` (default): every vehicle gets ``-G`` at every remaining step until the 60 s end (the published
  code's stated rule, "return -G for all the remaining steps"), so a crash never pays;
- ``"published"``: as ``"hold"``, but the episode terminates at the next multiple of 60 steps, which is what
  the published code does (it ends episodes at its batch boundaries); use it to compare with its numbers;
- ``"terminate"``: the episode terminates at the collision step.

Each reward is multiplied by ``reward_scale`` (the published learners divide by ``reward_norm = 800``).

**Scenarios** (random draws from the env's generator, seeded by ``reset(seed=...)``; with
``random_init=False`` the published code's deterministic seed-0 case). *Catch-up*: every headway ``h*``
except the first, ``h_0 = h* (1.5 + U(0, 1))`` (``2 h*``), all speeds ``v*``, leader at ``v*``. *Slow-down*:
every headway ``h*``, every speed ``v* (1.5 + U(0, 1))`` (``2 v*``; it may exceed ``v_max``, as published,
and is then clipped at the first step), and the leader slows linearly from that speed to ``v*`` over the
first 300 steps (30 s), then keeps ``v*``.

**Observations.** Per vehicle 5 features, normalised as published: ``(v_i - v*) / v*``, ``clip((v_{i-1} -
v_i) / 5, -2, 2)``, ``clip((V(h_i) - v_i) / 5, -2, 2)``, ``(h_i + (v_{i-1} - v_i) dt - h*) / h*``,
``u_i / u_max``. An agent observes its own features, then (``observe_neighbours=True``, as the published
non-communicative IA2C agents do) those of the vehicles at offsets ``-1, +1, -2, +2, ...`` up to ``hops``,
zeros where the platoon has no such vehicle, so all agents have the same shape. :meth:`CACCEnv.state` is the
concatenation of the observations in agent order (``state_is_concat_obs``).

**Graph.** :func:`cacc_graph`: vehicles within ``hops`` positions communicate. The published code's neighbour
mask is ``i - 1`` and ``i + 1`` (``hops=1``, the default); its ``i +- 2`` lines are commented out.

**Infos** (every step, floats): the same platoon metrics in every agent's dict, ``"collision"`` (1 at the step
of the crash), ``"collided"`` (1 from then on), ``"headway_error"`` and ``"speed_error"`` (means over
vehicles of ``|h_i - h*|`` and ``|v_i - v*|``), ``"headway_mean"``, ``"speed_mean"``, ``"accel_abs_mean"``, and
``"test_reward"`` (the published evaluation's global reward ``sum_i r_i`` without soft penalty or scale: its
``R_bar`` metric is the mean of this over an episode's steps); and the agent's own ``"own_headway_error"``,
``"own_speed_error"``, ``"own_accel"``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import networkx as nx
import numpy as np
from gymnasium import spaces
from gymnasium.utils import EzPickle
from pettingzoo import ParallelEnv

from sb3_deco_envs.copying import CopiesState

SCENARIOS = ("catchup", "slowdown")
COLLISION_MODES = ("hold", "published", "terminate")
#: The published ``(alpha, beta)`` action settings of the OVM.
PUBLISHED_ACTIONS: tuple[tuple[float, float], ...] = ((0.0, 0.0), (0.5, 0.0), (0.0, 0.5), (0.5, 0.5))
N_FEATURES = 5


@dataclass(frozen=True)
class CACCConfig:
    """The model's constants; the defaults are the published configuration (module doc)."""

    dt: float = 0.1
    episode_seconds: float = 60.0
    headway_min: float = 1.0
    headway_stop: float = 5.0
    headway_go: float = 35.0
    speed_max: float = 30.0
    accel_min: float = -2.5
    accel_max: float = 2.5
    headway_target: float = 20.0
    speed_target: float = 15.0
    reward_speed: float = 1.0
    reward_accel: float = 0.1
    collision_penalty: float = 1000.0
    soft_weight: float = 5.0
    soft_headway: float = 10.0
    speed_diff_norm: float = 5.0
    #: "published" collisions end the episode at multiples of this many steps (the code's batch size)
    collision_hold_steps: int = 60
    #: slow-down: steps over which the leader decelerates to ``speed_target``
    slowdown_steps: int = 300

    @property
    def n_steps(self) -> int:
        """:return: steps per episode (600)"""
        return int(round(self.episode_seconds / self.dt))


def cacc_graph(n_vehicles: int = 8, hops: int = 1) -> nx.Graph:
    """
    :param n_vehicles: platoon size
    :param hops: vehicles at most this many positions apart are neighbours (1: the published ``i +- 1``)
    :return: the communication graph on nodes ``0..n_vehicles - 1`` (agent order)
    """
    if int(hops) < 1 or int(n_vehicles) < 1:
        raise ValueError(f"n_vehicles and hops must be >= 1, got {n_vehicles} and {hops}")
    graph = nx.Graph()
    graph.add_nodes_from(range(n_vehicles))
    graph.add_edges_from((i, j) for i in range(n_vehicles) for j in range(i + 1, min(n_vehicles, i + hops + 1)))
    return graph


def neighbour_offsets(hops: int) -> list[int]:
    """:return: the observed neighbours' offsets, nearest first and the vehicle ahead first: -1, +1, -2, +2, ..."""
    return [sign * d for d in range(1, hops + 1) for sign in (-1, 1)]


def ovm_speed(h: np.ndarray, cfg: CACCConfig) -> np.ndarray:
    """:return: the OVM's headway-to-velocity function ``V(h)`` (module doc), elementwise"""
    x = np.clip((h - cfg.headway_stop) / (cfg.headway_go - cfg.headway_stop), 0.0, 1.0)
    return 0.5 * cfg.speed_max * (1.0 - np.cos(np.pi * x))


def leader_profile(scenario: str, v_init: float, cfg: CACCConfig) -> np.ndarray:
    """:return: the leader's speed at steps ``0..T`` (``T + 1`` values)"""
    lead = np.full(cfg.n_steps + 1, cfg.speed_target)
    if scenario == "slowdown":
        k = min(cfg.slowdown_steps, lead.size)
        lead[:k] = np.linspace(v_init, cfg.speed_target, cfg.slowdown_steps)[:k]
    return lead


def initial_conditions(scenario: str, n: int, u: float | None, cfg: CACCConfig) -> tuple[np.ndarray, np.ndarray]:
    """
    :param u: the episode's uniform draw in ``[0, 1)``, or ``None`` for the deterministic case (factor 2)
    :return: initial headways and speeds ``(n,)``
    """
    factor = 2.0 if u is None else 1.5 + u
    h, v = np.full(n, cfg.headway_target), np.full(n, cfg.speed_target)
    if scenario == "catchup":
        h[0] = cfg.headway_target * factor
    else:
        v[:] = cfg.speed_target * factor
    return h, v


def platoon_step(
    h: np.ndarray,
    v: np.ndarray,
    lead: np.ndarray,
    lead_next: np.ndarray,
    alpha: np.ndarray,
    beta: np.ndarray,
    cfg: CACCConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    One OVM step of the platoon(s); arrays are ``(..., n)``, the leader's speeds ``(...,)``.

    :return: next headways, next speeds and the applied accelerations
    """
    v_ahead = np.concatenate([lead[..., None], v[..., :-1]], axis=-1)
    command = alpha * (ovm_speed(h, cfg) - v) + beta * (v_ahead - v)
    v_next = np.clip(v + np.clip(command, cfg.accel_min, cfg.accel_max) * cfg.dt, 0.0, cfg.speed_max)
    u = (v_next - v) / cfg.dt
    v_ahead_next = np.concatenate([lead_next[..., None], v_next[..., :-1]], axis=-1)
    h_next = h + 0.5 * cfg.dt * (v_ahead + v_ahead_next - v - v_next)
    return h_next, v_next, u


def deviation_rewards(h: np.ndarray, v: np.ndarray, u: np.ndarray, cfg: CACCConfig) -> tuple[np.ndarray, np.ndarray]:
    """:return: the published evaluation reward ``-(h - h*)^2 - a (v - v*)^2 - b u^2`` and the soft penalty term"""
    base = -((h - cfg.headway_target) ** 2) - cfg.reward_speed * (v - cfg.speed_target) ** 2 - cfg.reward_accel * u**2
    soft = -cfg.soft_weight * np.minimum(h - cfg.soft_headway, 0.0) ** 2
    return base, soft


def vehicle_features(h: np.ndarray, v: np.ndarray, u: np.ndarray, lead: np.ndarray, cfg: CACCConfig) -> np.ndarray:
    """:return: ``(..., n, 5)`` normalised features of every vehicle (module doc), float64"""
    v_ahead = np.concatenate([lead[..., None], v[..., :-1]], axis=-1)
    return np.stack(
        [
            (v - cfg.speed_target) / cfg.speed_target,
            np.clip((v_ahead - v) / cfg.speed_diff_norm, -2.0, 2.0),
            np.clip((ovm_speed(h, cfg) - v) / cfg.speed_diff_norm, -2.0, 2.0),
            (h + (v_ahead - v) * cfg.dt - cfg.headway_target) / cfg.headway_target,
            u / cfg.accel_max,
        ],
        axis=-1,
    )


def neighbour_index(n: int, hops: int, observe_neighbours: bool) -> np.ndarray:
    """:return: ``(n, k)`` vehicle indices each agent observes (itself first); ``n`` marks a missing neighbour"""
    offsets = [0] + (neighbour_offsets(hops) if observe_neighbours else [])
    return np.array([[i + d if 0 <= i + d < n else n for d in offsets] for i in range(n)], dtype=np.int64)


def gather_observations(features: np.ndarray, index: np.ndarray) -> np.ndarray:
    """:return: ``(..., n, k * 5)`` float32 observations from ``(..., n, 5)`` features (zeros for missing)"""
    padded = np.concatenate([features, np.zeros_like(features[..., :1, :])], axis=-2)
    obs = padded[..., index, :]
    return obs.reshape(*obs.shape[:-2], -1).astype(np.float32)


def platoon_metrics(h: np.ndarray, v: np.ndarray, u: np.ndarray, cfg: CACCConfig) -> dict[str, np.ndarray]:
    """:return: the platoon-wide info metrics (module doc) of ``(..., n)`` arrays, each ``(...,)``"""
    return {
        "headway_error": np.abs(h - cfg.headway_target).mean(axis=-1),
        "speed_error": np.abs(v - cfg.speed_target).mean(axis=-1),
        "headway_mean": h.mean(axis=-1),
        "speed_mean": v.mean(axis=-1),
        "accel_abs_mean": np.abs(u).mean(axis=-1),
    }


def check_options(scenario: str, on_collision: str, n_vehicles: int, hops: int, actions: Any) -> np.ndarray:
    """:return: the actions as an ``(n_actions, 2)`` array of ``(alpha, beta)``; raises ValueError on bad input"""
    if scenario not in SCENARIOS:
        raise ValueError(f"scenario must be one of {SCENARIOS}, got {scenario!r}")
    if on_collision not in COLLISION_MODES:
        raise ValueError(f"on_collision must be one of {COLLISION_MODES}, got {on_collision!r}")
    if int(n_vehicles) < 2 or int(hops) < 1:
        raise ValueError(f"n_vehicles must be >= 2 and hops >= 1, got {n_vehicles} and {hops}")
    table = np.asarray(actions, dtype=np.float64)
    if table.ndim != 2 or table.shape[1] != 2 or len(table) < 1:
        raise ValueError(f"actions must be a list of (alpha, beta) pairs, got {actions!r}")
    return table


class CACCEnv(CopiesState, ParallelEnv, EzPickle):
    """
    A CACC platoon (module doc); agent ``vehicle_i`` controls vehicle ``i``.

    :param scenario: ``"catchup"`` or ``"slowdown"``
    :param n_vehicles: platoon size (8 as published)
    :param hops: neighbourhood radius of the graph and of the observation (1 as published)
    :param observe_neighbours: observe the neighbours' features too (the published IA2C observation)
    :param on_collision: ``"hold"``, ``"published"`` or ``"terminate"`` (module doc)
    :param soft_penalty: include the soft penalty below 10 m headway in the rewards (published training mode)
    :param random_init: draw the initial condition (else the deterministic case: ``2 h*`` or ``2 v*``)
    :param reward_scale: every reward is multiplied by it (infos are not)
    :param actions: the ``(alpha, beta)`` settings of the discrete actions
    :param render_mode: ``None`` or ``"rgb_array"`` (matplotlib)
    :param config: :class:`CACCConfig` field overrides (e.g. ``{"headway_target": 25.0}``)
    """

    metadata: dict[str, Any] = {"name": "cacc_v0", "render_modes": ["rgb_array"], "is_parallelizable": True}
    # The library's joint env then builds the state from the observations it holds.
    state_is_concat_obs = True

    def __init__(
        self,
        scenario: str = "catchup",
        n_vehicles: int = 8,
        hops: int = 1,
        observe_neighbours: bool = True,
        on_collision: str = "hold",
        soft_penalty: bool = True,
        random_init: bool = True,
        reward_scale: float = 1.0,
        actions: Any = PUBLISHED_ACTIONS,
        render_mode: str | None = None,
        config: dict[str, Any] | None = None,
    ) -> None:
        EzPickle.__init__(
            self, scenario, n_vehicles, hops, observe_neighbours, on_collision, soft_penalty, random_init,
            reward_scale, actions, render_mode, config,
        )  # fmt: skip
        self.action_table = check_options(scenario, on_collision, n_vehicles, hops, actions)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.cfg = dataclasses.replace(CACCConfig(), **(config or {}))
        self.scenario, self.on_collision = scenario, on_collision
        self.n_vehicles, self.hops = int(n_vehicles), int(hops)
        self.soft_penalty, self.random_init = bool(soft_penalty), bool(random_init)
        self.reward_scale = float(reward_scale)
        self.render_mode = render_mode
        self.possible_agents = [f"vehicle_{i}" for i in range(self.n_vehicles)]
        self.agents: list[str] = []
        self.graph = cacc_graph(self.n_vehicles, self.hops)
        self._index = neighbour_index(self.n_vehicles, self.hops, observe_neighbours)
        self.obs_dim = N_FEATURES * self._index.shape[1]
        obs_space = spaces.Box(-np.inf, np.inf, (self.obs_dim,), np.float32)
        self.observation_spaces = {a: obs_space for a in self.possible_agents}
        self.action_spaces = {a: spaces.Discrete(len(self.action_table)) for a in self.possible_agents}
        self.state_space = spaces.Box(-np.inf, np.inf, (self.n_vehicles * self.obs_dim,), np.float32)
        self._rng = np.random.default_rng()
        n = self.n_vehicles
        self._h, self._v, self._u = np.zeros(n), np.zeros(n), np.zeros(n)
        self._lead = np.zeros(self.cfg.n_steps + 1)
        self._t, self._collided, self._lead_x = 0, False, 0.0
        self._obs = np.zeros((n, self.obs_dim), np.float32)

    # ------------------------------------------------------------------ spaces and views
    def observation_space(self, agent: str) -> spaces.Space:
        """:return: the agent's observation space (the same object every call)"""
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        """:return: the agent's action space (the same object every call)"""
        return self.action_spaces[agent]

    @property
    def headways(self) -> np.ndarray:
        """``(n,)`` current headways (a copy)."""
        return self._h.copy()

    @property
    def speeds(self) -> np.ndarray:
        """``(n,)`` current speeds (a copy)."""
        return self._v.copy()

    @property
    def accels(self) -> np.ndarray:
        """``(n,)`` accelerations applied at the last step (a copy)."""
        return self._u.copy()

    @property
    def leader_speeds(self) -> np.ndarray:
        """``(T + 1,)`` the leader's speed profile of this episode (a copy)."""
        return self._lead.copy()

    @property
    def t(self) -> int:
        """Steps taken in this episode."""
        return self._t

    def state(self) -> np.ndarray:
        """:return: the concatenated observations of all agents, in agent order (float32)"""
        return self._obs.reshape(-1).copy()

    # ------------------------------------------------------------------ API
    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        """
        :param seed: seeds the env's generator (``None`` continues it)
        :param options: unused
        :return: observations and (empty) infos
        """
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        draw = float(self._rng.random()) if self.random_init else None
        self._h, self._v = initial_conditions(self.scenario, self.n_vehicles, draw, self.cfg)
        self._u = np.zeros(self.n_vehicles)
        self._lead = leader_profile(self.scenario, float(self._v[0]), self.cfg)
        self._t, self._collided, self._lead_x = 0, False, 0.0
        self.agents = list(self.possible_agents)
        self._observe()
        return self._split(self._obs), {a: {} for a in self.agents}

    def step(
        self, actions: dict[str, Any]
    ) -> tuple[dict[str, np.ndarray], dict[str, float], dict[str, bool], dict[str, bool], dict[str, dict[str, Any]]]:
        """
        :param actions: agent -> action index (every vehicle acts at every step)
        :return: observations, rewards, terminations, truncations, infos
        """
        if not self.agents:
            raise RuntimeError("the episode has ended: call reset() before step()")
        act = self._action_indices(actions)
        cfg, t = self.cfg, self._t
        crash = False
        if not self._collided:
            alpha, beta = self.action_table[act, 0], self.action_table[act, 1]
            lead, lead_next = np.asarray(self._lead[t]), np.asarray(self._lead[t + 1])
            self._h, self._v, self._u = platoon_step(self._h, self._v, lead, lead_next, alpha, beta, cfg)
            crash = bool(self._h.min() < cfg.headway_min)
            self._collided = crash
        self._lead_x += 0.5 * cfg.dt * (self._lead[t] + self._lead[t + 1])
        self._t = t + 1
        base, soft = deviation_rewards(self._h, self._v, self._u, cfg)
        if self._collided:
            base, soft = np.full(self.n_vehicles, -cfg.collision_penalty), np.zeros(self.n_vehicles)
        reward = (base + soft if self.soft_penalty else base) * self.reward_scale
        terminated = self._collided and (
            self.on_collision == "terminate"
            or (self.on_collision == "published" and self._t % cfg.collision_hold_steps == 0)
        )
        truncated = not terminated and self._t >= cfg.n_steps
        self._observe()
        infos = self._infos(crash, float(base.sum()))
        obs = self._split(self._obs)
        rewards = {a: float(reward[i]) for i, a in enumerate(self.agents)}
        terms = {a: terminated for a in self.agents}
        truncs = {a: truncated for a in self.agents}
        if terminated or truncated:
            self.agents = []
        return obs, rewards, terms, truncs, infos

    def render(self) -> np.ndarray | None:
        """:return: with ``render_mode="rgb_array"``, an RGB image of the platoon (positions behind the leader)"""
        if self.render_mode != "rgb_array":
            return None
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        x = -np.cumsum(self._h)
        fig, ax = plt.subplots(figsize=(8, 1.6), dpi=80)
        ax.scatter([0.0], [0.0], marker="s", s=80, color="black")
        ax.scatter(x, np.zeros_like(x), marker="s", s=80, c=self._v, cmap="viridis", vmin=0, vmax=self.cfg.speed_max)
        for i, xi in enumerate(x):
            ax.annotate(f"{self._v[i]:.1f}", (xi, 0.0), (0, 8), textcoords="offset points", ha="center", fontsize=7)
        ax.set_xlim(min(x.min(), -self.n_vehicles * self.cfg.headway_target) - 10, 10)
        ax.set_yticks([])
        ax.set_xlabel("position behind the leader (m)")
        status = ", collided" if self._collided else ""
        ax.set_title(
            f"{self.scenario}, t = {self._t * self.cfg.dt:.1f} s, leader {self._lead[self._t]:.1f} m/s{status}"
        )
        fig.tight_layout()
        fig.canvas.draw()
        image = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()  # type: ignore[attr-defined]
        plt.close(fig)
        return image

    def close(self) -> None:
        """Nothing to release."""

    # ------------------------------------------------------------------ internals
    def _action_indices(self, actions: dict[str, Any]) -> np.ndarray:
        try:
            act = np.array([int(actions[a]) for a in self.possible_agents], dtype=np.int64)
        except KeyError as err:
            raise ValueError(f"no action for agent {err.args[0]!r}; every vehicle acts at every step") from None
        if act.min() < 0 or act.max() >= len(self.action_table):
            raise ValueError(f"actions must lie in [0, {len(self.action_table)}), got {act.tolist()}")
        return act

    def _observe(self) -> None:
        lead = np.asarray(self._lead[self._t])
        features = vehicle_features(self._h, self._v, self._u, lead, self.cfg)
        self._obs = gather_observations(features, self._index)

    def _split(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        return {a: rows[i] for i, a in enumerate(self.possible_agents)}

    def _infos(self, crash: bool, test_reward: float) -> dict[str, dict[str, Any]]:
        cfg = self.cfg
        shared = {k: float(v) for k, v in platoon_metrics(self._h, self._v, self._u, cfg).items()}
        shared.update(collision=float(crash), collided=float(self._collided), test_reward=test_reward)
        own_h, own_v = np.abs(self._h - cfg.headway_target), np.abs(self._v - cfg.speed_target)
        return {
            a: {**shared, "own_headway_error": float(own_h[i]), "own_speed_error": float(own_v[i]),
                "own_accel": float(self._u[i])}
            for i, a in enumerate(self.possible_agents)
        }  # fmt: skip


def parallel_env(scenario: str = "catchup", **kwargs: Any) -> CACCEnv:
    """
    :param scenario: ``"catchup"`` or ``"slowdown"``
    :param kwargs: :class:`CACCEnv`'s
    :return: the env
    """
    return CACCEnv(scenario=scenario, **kwargs)


def catchup(**kwargs: Any) -> CACCEnv:
    """:return: the catch-up platoon (:class:`CACCEnv` keywords)"""
    return CACCEnv(scenario="catchup", **kwargs)


def slowdown(**kwargs: Any) -> CACCEnv:
    """:return: the slow-down platoon (:class:`CACCEnv` keywords)"""
    return CACCEnv(scenario="slowdown", **kwargs)
