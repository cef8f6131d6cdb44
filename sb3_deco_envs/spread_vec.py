"""Cooperative Spread, ``num_envs`` copies stepped at once with numpy: a drop-in for :mod:`sb3_deco_envs.spread`.

:class:`VectorSpread` reimplements mpe2's ``simple_spread_v4`` (world physics, discrete and continuous
action mapping, observations, rewards, truncation) on arrays of shape ``(n_agents, num_envs, ...)``, with
the three reward modes and the infos of :class:`sb3_deco_envs.spread.PrivateSpread`. Step for step it equals
``num_envs`` mpe2-backed :class:`~sb3_deco_envs.spread.PrivateSpread` copies reset with seeds ``seed + k``
(``tests/test_spread_vec.py`` checks observations, rewards, flags and infos, collisions included), at a
fraction of their cost.

The interface is *batched* (``is_batched = True``): ``reset`` and ``step`` take and return per-agent
arrays over copies, and copies whose episode ended are reset automatically, their last observation kept
in ``infos["final_obs"]``. :class:`sb3_deco.common.vec_env.batched.BatchedJointEnv` adapts it to the team's
joint env, so the team takes it in place of an env factory::

    from sb3_deco_envs.spread_vec import VectorSpread

    team = DecoTeam(QDeco, VectorSpread(num_envs=8, N=4, reward_mode="private"), graph, n_envs=8)

Use :meth:`VectorSpread.make_parallel_env` (the mpe2-backed env with the same settings) to evaluate or
render. Not supported: mpe2's ``curriculum``, ``terminate_on_success``, ``benchmark_data``, partial
observability (``num_*_neighbors``) and rendering; ``dynamic_rescaling`` only affects mpe2's rendering.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding

from sb3_deco_envs.spread import REWARD_MODES, PrivateSpread

# mpe2's constants for Spread (core.World, simple_env._set_action, simple_spread.Scenario).
DT = 0.1
DAMPING = 0.25
CONTACT_FORCE = 1e2
CONTACT_MARGIN = 1e-3
SENSITIVITY = 5.0  # agent.accel is None in Spread
AGENT_SIZE = 0.15
CAPTURE_RADIUS = 0.1
DIM_C = 2  # communication channels: in the observation, always zero since Spread agents are silent
N_ACTIONS = 5  # no-op, left, right, down, up

# Discrete action -> u, already scaled by the sensitivity as mpe2 does (u = ±1 then u *= 5).
_DISCRETE_U = np.array([[0.0, 0.0], [-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]]) * SENSITIVITY

# mpe2 keywords that VectorSpread does not implement, with the value that makes them a no-op.
_NOOP_MPE_KWARGS: dict[str, Any] = {
    "curriculum": False,
    "terminate_on_success": False,
    "benchmark_data": False,
    "num_agent_neighbors": None,
    "num_landmark_neighbors": None,
    "render_mode": None,
}


class VectorSpread:
    """``num_envs`` copies of Cooperative Spread with :class:`sb3_deco_envs.spread.PrivateSpread`'s rewards and infos.

    Arrays of agent ``i`` are ``(num_envs, ...)``; internally the state is agent-major, float64 as in mpe2.

    :param num_envs: number of copies stepped together.
    :param N: number of agents, and of landmarks.
    :param local_ratio: weight of the collision term; the coverage term gets ``1 - local_ratio``.
    :param max_cycles: steps per episode before every agent is truncated.
    :param continuous_actions: ``Box(0, 1, (5,))`` actions instead of ``Discrete(5)``.
    :param reward_mode: ``"shared"``, ``"private"`` or ``"nearest"`` (see :mod:`sb3_deco_envs.spread`).
    :param dynamic_rescaling: mpe2's rendering option; kept for :meth:`make_parallel_env` only.
    :param mpe_kwargs: other mpe2 keywords, accepted only at their no-op values (``curriculum=False``, ...).
    :raises ValueError: for an unknown reward mode, bad sizes, or an mpe2 feature that is not implemented.
    """

    # The team code detects batched envs by this flag, and builds the global state from the observations.
    is_batched = True
    state_is_concat_obs = True
    # No rendering here (make_parallel_env() renders); SB3's VecEnv views read the attribute.
    render_mode = None
    metadata: dict[str, Any] = {"name": "simple_spread_v3_vec", "render_modes": [], "is_parallelizable": True}

    def __init__(
        self,
        num_envs: int = 8,
        N: int = 4,
        local_ratio: float = 0.5,
        max_cycles: int = 30,
        continuous_actions: bool = False,
        reward_mode: str = "private",
        dynamic_rescaling: bool = False,
        **mpe_kwargs: Any,
    ) -> None:
        unsupported = sorted(
            f"{key}={value!r}"
            for key, value in mpe_kwargs.items()
            if key not in _NOOP_MPE_KWARGS or value != _NOOP_MPE_KWARGS[key]
        )
        if unsupported:
            raise ValueError(
                f"VectorSpread does not support {', '.join(unsupported)}; "
                "use sb3_deco_envs.spread.PrivateSpread for these"
            )
        if reward_mode not in REWARD_MODES:
            raise ValueError(f"reward_mode must be one of {REWARD_MODES}, got {reward_mode!r}")
        if int(num_envs) < 1 or int(N) < 1 or int(max_cycles) < 1:
            raise ValueError(f"num_envs, N and max_cycles must be >= 1, got {num_envs}, {N}, {max_cycles}")
        if not 0.0 <= local_ratio <= 1.0:
            raise ValueError(f"local_ratio is a proportion in [0, 1], got {local_ratio}")
        self.num_envs = int(num_envs)
        self.n_agents = self.n_landmarks = int(N)
        self.local_ratio = float(local_ratio)
        self.max_cycles = int(max_cycles)
        self.continuous_actions = bool(continuous_actions)
        self.reward_mode = reward_mode
        self.dynamic_rescaling = bool(dynamic_rescaling)
        self.possible_agents = [f"agent_{i}" for i in range(self.n_agents)]
        self.agents = list(self.possible_agents)

        n = self.n_agents
        # [vel, pos, N landmarks, N - 1 others, comm of N - 1 others], 2 floats each.
        self.obs_dim = 2 * (2 + self.n_landmarks + 2 * (n - 1))
        # Spaces built exactly as mpe2 builds them, so that they compare equal to mpe2's.
        obs_space = spaces.Box(
            low=-np.float32(np.inf), high=+np.float32(np.inf), shape=(self.obs_dim,), dtype=np.float32
        )
        act_space: spaces.Space = (
            spaces.Box(low=0, high=1, shape=(N_ACTIONS,)) if self.continuous_actions else spaces.Discrete(N_ACTIONS)
        )
        self.observation_spaces = {a: obs_space for a in self.possible_agents}
        self.action_spaces = {a: act_space for a in self.possible_agents}
        self.state_space = spaces.Box(
            low=-np.float32(np.inf), high=+np.float32(np.inf), shape=(n * self.obs_dim,), dtype=np.float32
        )

        # other_index[i] = the other agents in agent order, as mpe2's observation lists them.
        self._other_index = np.array([[j for j in range(n) if j != i] for i in range(n)], dtype=np.int64).reshape(
            n, n - 1
        )
        # Added to the pair distances so the diagonal (an agent with itself) divides by 1, not 0.
        self._eye = np.eye(n)[:, :, None]
        self._upper = np.triu(np.ones((n, n), dtype=bool), k=1)[:, :, None]
        # One generator per copy, as each mpe2 env has; unseeded until reset(seed=...).
        self._rngs: list[np.random.Generator] = [seeding.np_random(None)[0] for _ in range(self.num_envs)]
        e = self.num_envs
        self._pos = np.zeros((n, e, 2))
        self._vel = np.zeros((n, e, 2))
        self._landmarks = np.zeros((self.n_landmarks, e, 2))
        self._steps = np.zeros(e, dtype=np.int64)
        self._needs_reset = True
        self._update_geometry()

    # ------------------------------------------------------------------ spaces and views
    @property
    def num_agents(self) -> int:
        """Number of agents."""
        return self.n_agents

    def observation_space(self, agent: str) -> spaces.Space:
        """
        :param agent: agent name
        :return: its observation space (the same object on every call).
        """
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        """
        :param agent: agent name
        :return: its action space (the same object on every call).
        """
        return self.action_spaces[agent]

    @property
    def agent_pos(self) -> np.ndarray:
        """``(num_envs, N, 2)`` agent positions (a copy)."""
        return self._pos.transpose(1, 0, 2).copy()

    @property
    def agent_vel(self) -> np.ndarray:
        """``(num_envs, N, 2)`` agent velocities (a copy)."""
        return self._vel.transpose(1, 0, 2).copy()

    @property
    def landmark_pos(self) -> np.ndarray:
        """``(num_envs, N, 2)`` landmark positions (a copy)."""
        return self._landmarks.transpose(1, 0, 2).copy()

    @property
    def steps(self) -> np.ndarray:
        """``(num_envs,)`` steps taken in each copy's current episode (a copy)."""
        return self._steps.copy()

    def make_parallel_env(self, **overrides: Any) -> PrivateSpread:
        """The mpe2-backed env with the same settings, for evaluation and rendering.

        :param overrides: keywords of :class:`~sb3_deco_envs.spread.PrivateSpread` to change (e.g. ``render_mode``).
        :return: one :class:`~sb3_deco_envs.spread.PrivateSpread`.
        """
        kwargs: dict[str, Any] = {
            "N": self.n_agents,
            "local_ratio": self.local_ratio,
            "max_cycles": self.max_cycles,
            "continuous_actions": self.continuous_actions,
            "reward_mode": self.reward_mode,
            "dynamic_rescaling": self.dynamic_rescaling,
        }
        kwargs.update(overrides)
        return PrivateSpread(**kwargs)

    # ------------------------------------------------------------------ API
    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start a new episode in every copy.

        :param seed: copy ``k`` is seeded with ``seed + k``, as mpe2's ``reset(seed=seed + k)`` would be;
            ``None`` continues each copy's own generator.
        :param options: unused (as in mpe2's Spread).
        :return: agent -> ``(num_envs, obs_dim)`` float32 observations, and empty infos.
        """
        if seed is not None:
            self._rngs = [seeding.np_random(int(seed) + k)[0] for k in range(self.num_envs)]
        self._reset_copies(np.arange(self.num_envs))
        self._needs_reset = False
        return self._split(self._observe()), {}

    def step(
        self, actions: dict[str, Any]
    ) -> tuple[
        dict[str, np.ndarray],
        dict[str, np.ndarray],
        dict[str, np.ndarray],
        dict[str, np.ndarray],
        dict[str, Any],
    ]:
        """Advance every copy by one step; copies whose episode ends are reset.

        :param actions: agent -> ``(num_envs,)`` ints in ``[0, 5)`` (Discrete) or ``(num_envs, 5)`` floats
            (Box; clipped to ``[0, 1]`` as mpe2's wrapper does).
        :return: observations (of the new episode for copies that ended), rewards (float64), terminations
            (never, in Spread), truncations (at ``max_cycles``), each agent -> ``(num_envs, ...)``; and infos of
            per-copy arrays: ``"team_reward"``, ``"occupied_landmarks"``, ``"collisions"`` (as in
            :mod:`sb3_deco_envs.spread`), ``"done"``, and ``"final_obs"`` (agent -> last observations of the copies that
            ended, zeros elsewhere).
        :raises ValueError: for a missing agent, a bad shape or an out-of-range discrete action.
        """
        if self._needs_reset:
            raise RuntimeError("reset() must be called before step()")
        force = self._add_contact_forces(self._action_forces(actions))
        # mpe2's integrate_state: position with the old velocity, then damping, then force / mass (mass 1).
        self._pos = self._pos + self._vel * DT
        self._vel = self._vel * (1 - DAMPING) + force * DT
        self._update_geometry()
        self._steps += 1

        rewards, team_reward, occupied, collisions = self._rewards()
        obs = self._observe()
        done = self._steps >= self.max_cycles
        final_obs = np.zeros_like(obs)
        if done.any():
            ended = np.flatnonzero(done)
            final_obs[:, ended] = obs[:, ended]
            self._reset_copies(ended)
            obs = self._observe()
        n = self.n_agents
        truncated = np.broadcast_to(done, (n, self.num_envs)).copy()
        terminated = np.zeros((n, self.num_envs), dtype=bool)
        infos: dict[str, Any] = {
            "team_reward": team_reward,
            "occupied_landmarks": occupied,
            "collisions": collisions,
            "final_obs": self._split(final_obs),
            "done": done,
        }
        return self._split(obs), self._split(rewards), self._split(terminated), self._split(truncated), infos

    def close(self) -> None:
        """Nothing to release (no rendering)."""

    # ------------------------------------------------------------------ internals
    def _split(self, arrays: np.ndarray) -> dict[str, np.ndarray]:
        # Agent-major arrays: row i is agent i's contiguous (num_envs, ...) block.
        return {a: arrays[i] for i, a in enumerate(self.possible_agents)}

    def _reset_copies(self, ids: np.ndarray) -> None:
        # mpe2's reset_world draws, per env: each agent's position, then each landmark's, uniform in [-1, 1]^2.
        n = self.n_agents
        for k in ids:
            draws = self._rngs[k].uniform(-1, +1, (n + self.n_landmarks, 2))
            self._pos[:, k] = draws[:n]
            self._landmarks[:, k] = draws[n:]
        self._vel[:, ids] = 0.0
        self._steps[ids] = 0
        self._update_geometry()

    def _update_geometry(self) -> None:
        # Relative positions and distances at the current state, shared by observations, rewards and the next
        # step's contact forces. The subtractions and sqrt(dx^2 + dy^2) are mpe2's, elementwise.
        # rel[i, j] = pos_j - pos_i; lm_rel[i, k] = landmark_k - pos_i
        self._rel = self._pos[None, :] - self._pos[:, None]
        sq = np.square(self._rel)
        self._gap = np.sqrt(sq[..., 0] + sq[..., 1])
        self._lm_rel = self._landmarks[None, :] - self._pos[:, None]
        sq = np.square(self._lm_rel)
        self._lm_dist = np.sqrt(sq[..., 0] + sq[..., 1])

    def _action_forces(self, actions: dict[str, Any]) -> np.ndarray:
        n, e = self.n_agents, self.num_envs
        try:
            per_agent = [np.asarray(actions[a]) for a in self.possible_agents]
        except KeyError as err:
            raise ValueError(f"no action for agent {err.args[0]!r}; every agent acts at every step") from None
        if not self.continuous_actions:
            acts = np.stack([a.reshape(e) if a.size == e else a for a in per_agent])
            if acts.shape != (n, e) or not np.issubdtype(acts.dtype, np.integer):
                raise ValueError(f"discrete actions must be {e} integers per agent, got {acts.shape} {acts.dtype}")
            if acts.min() < 0 or acts.max() >= N_ACTIONS:
                raise ValueError(f"discrete actions must lie in [0, {N_ACTIONS}), got {acts.min()}..{acts.max()}")
            return _DISCRETE_U[acts]
        space = self.action_spaces[self.possible_agents[0]]
        assert isinstance(space, spaces.Box)
        u = np.zeros((n, e, 2))
        for i, act in enumerate(per_agent):
            if act.shape != (e, N_ACTIONS):
                raise ValueError(f"Box actions must be ({e}, {N_ACTIONS}) per agent, got {act.shape}")
            # Clip like mpe2's ClipOutOfBoundsWrapper, then u = (a2 - a1, a4 - a3) computed in the action's own
            # dtype (float32 arithmetic for float32 actions, as in mpe2), scaled in float64.
            act = np.clip(act, space.low, space.high)
            u[i, :, 0] = act[:, 2] - act[:, 1]
            u[i, :, 1] = act[:, 4] - act[:, 3]
        return u * SENSITIVITY

    def _add_contact_forces(self, force: np.ndarray) -> np.ndarray:
        # mpe2's get_collision_force for every agent pair (landmarks do not collide); even distant pairs get
        # a tiny softplus force, which mpe2 adds too.
        gap = self._gap + self._eye
        penetration = np.logaddexp(0, -(gap - (AGENT_SIZE + AGENT_SIZE)) / CONTACT_MARGIN) * CONTACT_MARGIN
        # Force on i from j: contact_force * (pos_i - pos_j) / dist * penetration, in mpe2's operation order.
        pair = CONTACT_FORCE * -self._rel / gap[..., None] * penetration[..., None]
        # mpe2 adds agent i's pair forces to its action force one at a time in order of j; keep that order
        # (float sums are not associative). The diagonal adds an exact zero.
        for j in range(self.n_agents):
            force = force + pair[:, j]
        return force

    def _rewards(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        n, lr = self.n_agents, self.local_ratio
        # Agents in contact (mpe2's is_collision: distance below the sum of sizes), never with themselves.
        touching = self._gap < AGENT_SIZE + AGENT_SIZE
        touching[np.arange(n), np.arange(n)] = False
        local = -touching.sum(axis=1).astype(np.float64)  # (n, e): -1 per other agent in contact
        # cover[k] = min over agents of d(landmark k, agent); mpe2's global reward subtracts them in order.
        cover = self._lm_dist.min(axis=0)
        global_reward = np.zeros(self.num_envs)
        for k in range(self.n_landmarks):
            global_reward = global_reward - cover[k]
        shared = global_reward[None, :] * (1 - lr) + local * lr
        if self.reward_mode == "shared":
            rewards = shared
        elif self.reward_mode == "private":
            rewards = -n * (1.0 - lr) * cover + lr * local
        else:  # "nearest": each agent's distance to its own closest landmark
            rewards = -self._lm_dist.min(axis=1) + local
        # Mean over agents along a contiguous last axis, as np.mean over sb3_deco_envs.spread's list of rewards.
        team_reward = np.ascontiguousarray(shared.T).mean(axis=1)
        occupied = (cover < CAPTURE_RADIUS).sum(axis=0)
        collisions = (touching & self._upper).sum(axis=(0, 1))
        return rewards, team_reward, occupied, collisions

    def _observe(self) -> np.ndarray:
        # Agent-major (n, e, obs_dim) float32: [vel, pos, landmark_k - pos, other_j - pos, comm], as mpe2's
        # observation() concatenates them, then cast to float32 as mpe2's observe() does.
        n, e, nl = self.n_agents, self.num_envs, self.n_landmarks
        out = np.empty((n, e, self.obs_dim // 2, 2), dtype=np.float32)
        out[:, :, 0] = self._vel
        out[:, :, 1] = self._pos
        out[:, :, 2 : 2 + nl] = self._lm_rel.transpose(0, 2, 1, 3)
        others = self._rel[np.arange(n)[:, None], self._other_index]  # (n, n - 1, e, 2)
        out[:, :, 2 + nl : 1 + nl + n] = others.transpose(0, 2, 1, 3)
        out[:, :, 1 + nl + n :] = 0.0
        return out.reshape(n, e, self.obs_dim)


def batched_env(**kwargs: Any) -> VectorSpread:
    """Build a :class:`VectorSpread`.

    :param kwargs: keywords of :class:`VectorSpread` (``num_envs``, ``N``, ``local_ratio``, ``max_cycles``,
        ``continuous_actions``, ``reward_mode``, ``dynamic_rescaling``).
    :return: the batched environment.
    """
    return VectorSpread(**kwargs)
