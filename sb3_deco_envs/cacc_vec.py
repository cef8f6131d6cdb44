"""The CACC platoon of :mod:`sb3_deco_envs.cacc`, ``num_envs`` copies stepped at once with numpy arrays.

:class:`VectorCACC` runs the same model functions as :class:`sb3_deco_envs.cacc.CACCEnv` (``platoon_step``,
``deviation_rewards``, ``vehicle_features``, ...) on ``(num_envs, n_vehicles)`` arrays. These are elementwise
operations in the same order, so step for step it gives what ``num_envs`` :class:`~sb3_deco_envs.cacc.CACCEnv` copies
reset with seeds ``seed + k`` give, bit for bit (``tests/test_cacc.py`` checks observations, rewards, flags,
infos and auto-resets across collisions and episode ends). One numpy call covers all copies, so stepping 8
copies costs about as much as stepping one.

The interface is *batched* (``is_batched = True``, as :class:`sb3_deco_envs.spread_vec.VectorSpread`): per-agent arrays
over copies, and copies whose episode ended are reset automatically, their last observations kept in
``infos["final_obs"]``. The team takes it in place of an env factory::

    from sb3_deco_envs.cacc_vec import VectorCACC

    team = DecoTeam(QDeco, VectorCACC(num_envs=8, scenario="catchup"), cacc_graph(8), n_envs=8)

:meth:`VectorCACC.make_parallel_env` gives the equal ``ParallelEnv`` (for evaluation and rendering).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_deco_envs.cacc import (
    N_FEATURES,
    PUBLISHED_ACTIONS,
    CACCConfig,
    CACCEnv,
    cacc_graph,
    check_options,
    deviation_rewards,
    gather_observations,
    initial_conditions,
    leader_profile,
    neighbour_index,
    platoon_metrics,
    platoon_step,
    vehicle_features,
)

#: The per-agent infos of :class:`~sb3_deco_envs.cacc.CACCEnv`, here ``(num_envs, n_vehicles)`` arrays.
OWN_INFOS = ("own_headway_error", "own_speed_error", "own_accel")


class VectorCACC:
    """
    ``num_envs`` copies of :class:`sb3_deco_envs.cacc.CACCEnv`; the keywords are the same (no rendering).

    :param num_envs: number of copies stepped together
    :param scenario: ``"catchup"`` or ``"slowdown"``
    :param n_vehicles: platoon size
    :param hops: neighbourhood radius of the graph and of the observation
    :param observe_neighbours: observe the neighbours' features too
    :param on_collision: ``"hold"``, ``"published"`` or ``"terminate"``
    :param soft_penalty: include the soft penalty below 10 m headway in the rewards
    :param random_init: draw the initial condition (else the deterministic case)
    :param reward_scale: every reward is multiplied by it
    :param actions: the ``(alpha, beta)`` settings of the discrete actions
    :param config: :class:`~sb3_deco_envs.cacc.CACCConfig` field overrides
    """

    is_batched = True
    state_is_concat_obs = True
    render_mode = None
    metadata: dict[str, Any] = {"name": "cacc_vec_v0", "render_modes": [], "is_parallelizable": True}

    def __init__(
        self,
        num_envs: int = 8,
        scenario: str = "catchup",
        n_vehicles: int = 8,
        hops: int = 1,
        observe_neighbours: bool = True,
        on_collision: str = "hold",
        soft_penalty: bool = True,
        random_init: bool = True,
        reward_scale: float = 1.0,
        actions: Any = PUBLISHED_ACTIONS,
        config: dict[str, Any] | None = None,
    ) -> None:
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.action_table = check_options(scenario, on_collision, n_vehicles, hops, actions)
        self._kwargs: dict[str, Any] = dict(
            scenario=scenario, n_vehicles=n_vehicles, hops=hops, observe_neighbours=observe_neighbours,
            on_collision=on_collision, soft_penalty=soft_penalty, random_init=random_init,
            reward_scale=reward_scale, actions=actions, config=config,
        )  # fmt: skip
        self.cfg = dataclasses.replace(CACCConfig(), **(config or {}))
        self.num_envs, self.scenario, self.on_collision = int(num_envs), scenario, on_collision
        self.n_vehicles, self.hops = int(n_vehicles), int(hops)
        self.soft_penalty, self.random_init = bool(soft_penalty), bool(random_init)
        self.reward_scale = float(reward_scale)
        self.possible_agents = [f"vehicle_{i}" for i in range(self.n_vehicles)]
        self.agents = list(self.possible_agents)
        self.graph = cacc_graph(self.n_vehicles, self.hops)
        self._index = neighbour_index(self.n_vehicles, self.hops, observe_neighbours)
        self.obs_dim = N_FEATURES * self._index.shape[1]
        obs_space = spaces.Box(-np.inf, np.inf, (self.obs_dim,), np.float32)
        self.observation_spaces = {a: obs_space for a in self.possible_agents}
        self.action_spaces = {a: spaces.Discrete(len(self.action_table)) for a in self.possible_agents}
        self.state_space = spaces.Box(-np.inf, np.inf, (self.n_vehicles * self.obs_dim,), np.float32)
        e, n = self.num_envs, self.n_vehicles
        self._rngs = [np.random.default_rng() for _ in range(e)]
        self._h, self._v, self._u = np.zeros((e, n)), np.zeros((e, n)), np.zeros((e, n))
        self._lead = np.zeros((e, self.cfg.n_steps + 1))
        self._t = np.zeros(e, dtype=np.int64)
        self._collided = np.zeros(e, dtype=bool)
        self._needs_reset = True

    # ------------------------------------------------------------------ spaces and views
    @property
    def num_agents(self) -> int:
        """Number of agents (vehicles)."""
        return self.n_vehicles

    def observation_space(self, agent: str) -> spaces.Space:
        """:return: the agent's observation space (the same object every call)"""
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        """:return: the agent's action space (the same object every call)"""
        return self.action_spaces[agent]

    @property
    def headways(self) -> np.ndarray:
        """``(num_envs, n)`` current headways (a copy)."""
        return self._h.copy()

    @property
    def speeds(self) -> np.ndarray:
        """``(num_envs, n)`` current speeds (a copy)."""
        return self._v.copy()

    @property
    def steps(self) -> np.ndarray:
        """``(num_envs,)`` steps taken in each copy's current episode (a copy)."""
        return self._t.copy()

    def make_parallel_env(self, **overrides: Any) -> CACCEnv:
        """
        :param overrides: :class:`~sb3_deco_envs.cacc.CACCEnv` keywords to change (e.g. ``render_mode="rgb_array"``)
        :return: the ``ParallelEnv`` with the same settings
        """
        return CACCEnv(**{**self._kwargs, **overrides})

    # ------------------------------------------------------------------ API
    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """
        :param seed: copy ``k`` is seeded with ``seed + k``; ``None`` continues each copy's generator
        :param options: unused
        :return: agent -> ``(num_envs, obs_dim)`` float32 observations, and empty infos
        """
        if seed is not None:
            self._rngs = [np.random.default_rng(int(seed) + k) for k in range(self.num_envs)]
        self._reset_copies(np.arange(self.num_envs))
        self._needs_reset = False
        return self._split(self._observe()), {}

    def step(
        self, actions: dict[str, Any]
    ) -> tuple[
        dict[str, np.ndarray], dict[str, np.ndarray], dict[str, np.ndarray], dict[str, np.ndarray], dict[str, Any]
    ]:
        """
        Advance every copy by one step; copies whose episode ends are reset.

        :param actions: agent -> ``(num_envs,)`` action indices
        :return: observations (of the new episode for copies that ended), rewards, terminations, truncations, each
            agent -> ``(num_envs,)``; and infos: the platoon metrics of :mod:`sb3_deco_envs.cacc` as ``(num_envs,)``
            arrays,
            the per-agent ones as ``(num_envs, n_vehicles)`` arrays, ``"done"`` and ``"final_obs"``
        """
        if self._needs_reset:
            raise RuntimeError("reset() must be called before step()")
        cfg, e, n = self.cfg, self.num_envs, self.n_vehicles
        act = self._action_indices(actions)
        rows = np.arange(e)
        lead, lead_next = self._lead[rows, self._t], self._lead[rows, self._t + 1]
        alpha, beta = self.action_table[act, 0], self.action_table[act, 1]
        h, v, u = platoon_step(self._h, self._v, lead, lead_next, alpha, beta, cfg)
        held = self._collided[:, None]  # a collided platoon stops evolving
        self._h, self._v, self._u = np.where(held, self._h, h), np.where(held, self._v, v), np.where(held, self._u, u)
        crash = ~self._collided & (self._h.min(axis=1) < cfg.headway_min)
        self._collided = self._collided | crash
        self._t = self._t + 1
        base, soft = deviation_rewards(self._h, self._v, self._u, cfg)
        base = np.where(self._collided[:, None], -cfg.collision_penalty, base)
        soft = np.where(self._collided[:, None], 0.0, soft)
        reward = (base + soft if self.soft_penalty else base) * self.reward_scale
        if self.on_collision == "terminate":
            terminated = self._collided.copy()
        elif self.on_collision == "published":
            terminated = self._collided & (self._t % cfg.collision_hold_steps == 0)
        else:
            terminated = np.zeros(e, dtype=bool)
        truncated = ~terminated & (self._t >= cfg.n_steps)
        done = terminated | truncated
        infos: dict[str, Any] = platoon_metrics(self._h, self._v, self._u, cfg)
        infos.update(collision=crash.astype(np.float64), collided=self._collided.astype(np.float64))
        infos["test_reward"] = base.sum(axis=1)
        infos["own_headway_error"] = np.abs(self._h - cfg.headway_target)
        infos["own_speed_error"] = np.abs(self._v - cfg.speed_target)
        infos["own_accel"] = self._u.copy()
        obs = self._observe()
        final_obs = np.zeros_like(obs)
        if done.any():
            ended = np.flatnonzero(done)
            final_obs[:, ended] = obs[:, ended]
            self._reset_copies(ended)
            obs = self._observe()
        infos["final_obs"], infos["done"] = self._split(final_obs), done
        flags = (np.broadcast_to(terminated, (n, e)), np.broadcast_to(truncated, (n, e)))
        return self._split(obs), self._split(reward.T), self._split(flags[0]), self._split(flags[1]), infos

    def close(self) -> None:
        """Nothing to release."""

    # ------------------------------------------------------------------ internals
    def _split(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        # Agent-major arrays: row i is vehicle i's (num_envs, ...) block.
        return {a: np.ascontiguousarray(rows[i]) for i, a in enumerate(self.possible_agents)}

    def _action_indices(self, actions: dict[str, Any]) -> np.ndarray:
        e = self.num_envs
        try:
            act = np.stack([np.asarray(actions[a]).reshape(e) for a in self.possible_agents], axis=1)
        except KeyError as err:
            raise ValueError(f"no action for agent {err.args[0]!r}; every vehicle acts at every step") from None
        if not np.issubdtype(act.dtype, np.integer) or act.min() < 0 or act.max() >= len(self.action_table):
            raise ValueError(f"actions must be integers in [0, {len(self.action_table)}), {e} per agent")
        return act

    def _reset_copies(self, ids: np.ndarray) -> None:
        for k in ids:
            draw = float(self._rngs[k].random()) if self.random_init else None
            self._h[k], self._v[k] = initial_conditions(self.scenario, self.n_vehicles, draw, self.cfg)
            self._lead[k] = leader_profile(self.scenario, float(self._v[k, 0]), self.cfg)
        self._u[ids] = 0.0
        self._t[ids] = 0
        self._collided[ids] = False

    def _observe(self) -> np.ndarray:
        lead = self._lead[np.arange(self.num_envs), self._t]
        obs = gather_observations(vehicle_features(self._h, self._v, self._u, lead, self.cfg), self._index)
        return obs.transpose(1, 0, 2)  # (n, num_envs, obs_dim)


def batched_env(**kwargs: Any) -> VectorCACC:
    """
    :param kwargs: :class:`VectorCACC` keywords
    :return: the batched env
    """
    return VectorCACC(**kwargs)
