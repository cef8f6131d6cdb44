"""Traffic-signal control on SUMO through sumo-rl, as PettingZoo ``ParallelEnv`` s for :class:`~sb3_deco.DecoTeam`.

Each traffic light is an agent (sumo-rl's ``TrafficSignal``): it observes its green phase (one-hot), whether its
minimum green time has passed, and the density and queue of each incoming lane; it picks the next green phase
every ``delta_time`` simulated seconds; its private reward is the change in the accumulated waiting time of the
vehicles on its incoming lanes (sumo-rl's ``"diff-waiting-time"``). All of sumo-rl's defaults are kept; the
RESCO networks (Ault & Sharon, "Reinforcement Learning Benchmarks for Traffic Signal Control", NeurIPS 2021
Datasets and Benchmarks) that sumo-rl ships are :data:`RESCO_NETWORKS`::

    from sb3_deco_envs import sumo, sumo_graph
    make_env = sumo.resco_factory("grid4x4")            # 16 agents, Discrete(8), 33 floats, 720 steps of 5 s
    graph = sumo_graph.env_graph(make_env())            # the road network's signal graph (a 4x4 grid)
    team = DecoTeam(QDeco, make_env, graph)

Importing this module sets ``SUMO_HOME`` to the ``sumo`` wheel's folder (``pip install eclipse-sumo``) when it is
unset, and ``LIBSUMO_AS_TRACI=1`` unless it is set: libsumo runs SUMO inside this process (on grid4x4 here, 40–45
env steps/s against TraCI's 1.7, whose every query is a socket round trip); ``LIBSUMO_AS_TRACI=0`` before the
import selects TraCI. **libsumo runs one simulation per process**: an env that would start a simulation while
another's runs is refused with an error (libsumo would break the first). Hence, with libsumo, ``n_envs > 1``
copies need one worker process each (:func:`copies_kwargs`: ``DecoTeam(..., n_envs=k, env_workers=k)``), and an
evaluation env can start only once the training env is closed (``team.close()``); TraCI has neither limit. An
episode's simulation is closed at its last step (its trip statistics are read then), so envs whose episodes have
ended never block another.

Seeds: ``reset(seed=s)`` runs SUMO with ``--seed s`` and seeds a stream from which the following unseeded resets
draw their SUMO seeds, so a seeded sequence of episodes repeats exactly and its episodes differ.

At each episode's last step every agent's info holds SUMO's own trip statistics (:data:`TRIP_KEYS`), read from
its ``tripinfo`` output with unfinished and undeparted vehicles included, as RESCO computes them.
"""

from __future__ import annotations

import functools
import os
import shutil
import tempfile
import types
import weakref
import xml.etree.ElementTree as ElementTree
from collections.abc import Callable
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import EzPickle
from pettingzoo import ParallelEnv


def _configure_sumo() -> None:
    """``SUMO_HOME`` from the ``sumo`` wheel when unset; libsumo unless ``LIBSUMO_AS_TRACI`` says otherwise."""
    if "SUMO_HOME" not in os.environ:
        try:
            import sumo
        except ModuleNotFoundError:
            raise ModuleNotFoundError(
                "SUMO not found: pip install sb3_deco[sumo] (the eclipse-sumo wheel), or set SUMO_HOME"
            ) from None
        os.environ["SUMO_HOME"] = os.path.dirname(sumo.__file__)
    flag = os.environ.get("LIBSUMO_AS_TRACI")
    if flag is None:
        os.environ["LIBSUMO_AS_TRACI"] = "1"
    elif flag.strip().lower() in ("", "0", "false", "no"):
        del os.environ["LIBSUMO_AS_TRACI"]  # traci and sumo-rl only test whether the variable exists


_configure_sumo()
import sumo_rl  # noqa: E402
import sumo_rl.environment.env as sumo_rl_env  # noqa: E402


def bridge_pettingzoo() -> None:
    """
    sumo-rl 1.4.5 calls ``pettingzoo.utils.agent_selector(...)``, which PettingZoo 1.25 turned into a module (the
    class is ``agent_selector.AgentSelector``), so its own AEC and parallel envs fail with ``TypeError: 'module'
    object is not callable``. Point sumo-rl's name at the class (in sumo-rl's namespace; no file is changed).
    """
    selector = getattr(sumo_rl_env, "agent_selector", None)
    if isinstance(selector, types.ModuleType):
        sumo_rl_env.agent_selector = selector.AgentSelector


bridge_pettingzoo()

#: Whether sumo-rl drives SUMO through libsumo (in process, one simulation per process) rather than TraCI.
#:
#: :meta hide-value:
USES_LIBSUMO: bool = bool(sumo_rl_env.LIBSUMO)
#: The folder of sumo-rl's networks (in the installed sumo-rl package).
#:
#: :meta hide-value:
NETS = os.path.join(os.path.dirname(sumo_rl.__file__), "nets")

#: The RESCO networks sumo-rl ships (as ``sumo_rl.environment.resco_envs`` sets them up): files under
#: :data:`NETS` ``/RESCO``, the simulated start and the episode length in seconds.
#:
#: :meta hide-value:
RESCO_NETWORKS: dict[str, dict[str, Any]] = {
    "grid4x4": {"net": "grid4x4/grid4x4.net.xml", "route": "grid4x4/grid4x4_1.rou.xml", "begin": 0},
    "arterial4x4": {"net": "arterial4x4/arterial4x4.net.xml", "route": "arterial4x4/arterial4x4_1.rou.xml", "begin": 0},
    **{
        name: {"net": f"{name}/{name}.net.xml", "route": f"{name}/{name}.rou.xml", "begin": begin}
        for name, begin in (
            ("cologne1", 25200),
            ("cologne3", 25200),
            ("cologne8", 25200),
            ("ingolstadt1", 57600),
            ("ingolstadt7", 57600),
            ("ingolstadt21", 57600),
        )
    },
}
RESCO_SECONDS = 3600

#: Trip statistics in the last step's infos: mean trip time (``duration``) and waiting time of the vehicles that
#: departed (arrived or still driving at the end), mean delay (``timeLoss + departDelay``) over those and the
#: vehicles still waiting to depart (``end − desired depart``), RESCO's delay; and the vehicle counts.
TRIP_KEYS = (
    "trip_time",
    "delay",
    "waiting_time",
    "vehicles_arrived",
    "vehicles_running",
    "vehicles_undeparted",
)

#: sumo-rl's network-wide metrics in every step's infos: vehicles stopped and their summed waiting time, the mean
#: waiting time and the mean speed (m/s) of the vehicles in the network at that step.
SYSTEM_KEYS = ("system_total_stopped", "system_total_waiting_time", "system_mean_waiting_time", "system_mean_speed")

_libsumo_holder: weakref.ReferenceType[SumoParallelEnv] | None = None


def _check_libsumo_free(env: SumoParallelEnv | None) -> None:
    """:raises RuntimeError: with libsumo, when another env's simulation is running in this process"""
    if not USES_LIBSUMO or _libsumo_holder is None:
        return
    holder = _libsumo_holder()
    if holder is not None and holder is not env and holder.simulation_running:
        raise RuntimeError(
            "libsumo runs one SUMO simulation per process and another SumoParallelEnv's is running: close it first "
            "(env.close() or team.close()), give each copy its own worker process (DecoTeam(..., n_envs=k, "
            "env_workers=k), see sb3_deco_envs.sumo.copies_kwargs), or set LIBSUMO_AS_TRACI=0 before importing "
            "sb3_deco_envs.sumo"
        )


def read_tripinfo(path: str) -> dict[str, float]:
    """
    Trip statistics of one episode from SUMO's ``tripinfo`` output (written with ``write-unfinished`` and
    ``write-undeparted``), as RESCO's ``readXML.py`` computes them.

    :param path: the tripinfo file
    :return: :data:`TRIP_KEYS`; means are NaN where no vehicle counts
    """
    departed: list[tuple[float, float, float]] = []  # (duration, waitingTime, timeLoss + departDelay)
    undeparted: list[float] = []  # departDelay (end − desired depart)
    arrived = 0
    for _, element in ElementTree.iterparse(path):
        if element.tag != "tripinfo":
            continue
        attrib = element.attrib
        if float(attrib["depart"]) < 0:
            undeparted.append(float(attrib["departDelay"]))
        else:
            departed.append(
                (
                    float(attrib["duration"]),
                    float(attrib["waitingTime"]),
                    float(attrib["timeLoss"]) + float(attrib["departDelay"]),
                )
            )
            arrived += float(attrib["arrival"]) >= 0
        element.clear()
    rows = np.array(departed, dtype=np.float64).reshape(-1, 3)
    delays = np.concatenate([rows[:, 2], np.asarray(undeparted, dtype=np.float64)])
    return {
        "trip_time": float(rows[:, 0].mean()) if len(rows) else float("nan"),
        "delay": float(delays.mean()) if len(delays) else float("nan"),
        "waiting_time": float(rows[:, 1].mean()) if len(rows) else float("nan"),
        "vehicles_arrived": float(arrived),
        "vehicles_running": float(len(rows) - arrived),
        "vehicles_undeparted": float(len(undeparted)),
    }


class SumoParallelEnv(ParallelEnv, EzPickle):
    """
    sumo-rl's multi-agent ``SumoEnvironment`` as a PettingZoo ``ParallelEnv``: one agent per traffic light, all
    acting every ``delta_time`` seconds, episodes that end by truncation after ``num_seconds``.

    :param net_file: the SUMO network (``.net.xml``)
    :param route_file: its demand (``.rou.xml``)
    :param trip_stats: write SUMO's ``tripinfo`` output to a temporary folder and put :data:`TRIP_KEYS` into
        the last step's infos (the simulation closes at an episode's last step either way)
    :param sumo_kwargs: ``sumo_rl.SumoEnvironment``'s arguments (``num_seconds``, ``delta_time``,
        ``yellow_time``, ``min_green``, ``reward_fn``, ``fixed_ts``, ``sumo_seed``, ...), sumo-rl's defaults
        otherwise; ``fixed_ts=True`` runs the network's own signal programmes and ignores the actions
    """

    metadata = {"name": "sumo_rl_parallel_v0", "render_modes": [], "is_parallelizable": True}
    #: The global state is the agents' observations concatenated (the team builds it from them).
    state_is_concat_obs = True
    #: The numeric infos evaluation records per episode (``DecoTeam.evaluate_episodes``, ``sb3-deco evaluate``):
    #: the trip statistics of the last step (with ``trip_stats``) and sumo-rl's network-wide metrics of every step.
    info_keys = TRIP_KEYS + SYSTEM_KEYS
    render_mode = None

    def __init__(self, net_file: str, route_file: str, trip_stats: bool = True, **sumo_kwargs: Any):
        EzPickle.__init__(self, net_file, route_file, trip_stats, **sumo_kwargs)
        if sumo_kwargs.get("single_agent"):
            raise ValueError("single_agent=True is sumo-rl's gymnasium env; SumoParallelEnv is multi-agent")
        if sumo_kwargs.get("use_gui") or sumo_kwargs.get("render_mode"):
            raise ValueError("use_gui and render_mode are not supported here; use sumo_rl.parallel_env for the GUI")
        _check_libsumo_free(None)
        self.net_file, self.route_file = net_file, route_file
        self._user_cmd: str | None = sumo_kwargs.pop("additional_sumo_cmd", None)
        if trip_stats and "--tripinfo-output" in (self._user_cmd or ""):
            raise ValueError("additional_sumo_cmd sets --tripinfo-output, which trip_stats uses: pass trip_stats=False")
        self._default_seed = sumo_kwargs.get("sumo_seed", "random")
        self.trip_stats = bool(trip_stats)
        self._trip_dir: str | None = None
        if self.trip_stats and any(c.isspace() for c in tempfile.gettempdir()):
            # sumo-rl splits its extra command line on spaces
            raise ValueError(
                f"trip_stats needs a temporary folder without spaces, got {tempfile.gettempdir()!r}: set TMPDIR, "
                "or pass trip_stats=False"
            )
        self.sumo_env = sumo_rl.SumoEnvironment(net_file=net_file, route_file=route_file, **sumo_kwargs)
        self.fixed_ts = bool(self.sumo_env.fixed_ts)
        self.possible_agents: list[str] = list(self.sumo_env.ts_ids)
        self.agents: list[str] = []
        # Fixed objects: sumo-rl rebuilds its traffic signals (and their spaces) at every reset.
        self.observation_spaces = {a: self.sumo_env.observation_spaces(a) for a in self.possible_agents}
        self.action_spaces = {a: self.sumo_env.action_spaces(a) for a in self.possible_agents}
        low = np.concatenate([self.observation_spaces[a].low for a in self.possible_agents])
        high = np.concatenate([self.observation_spaces[a].high for a in self.possible_agents])
        self.state_space = spaces.Box(low, high, dtype=np.float32)
        self._rng: np.random.Generator | None = None
        self._episode = 0
        self._trip_file: str | None = None
        self._last_obs: dict[str, np.ndarray] = {}

    # ------------------------------------------------------------------ PettingZoo API
    def observation_space(self, agent: str) -> spaces.Space:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self.action_spaces[agent]

    @property
    def graph(self) -> Any:
        """The road network's signal graph on the agents (:func:`sb3_deco_envs.sumo_graph.env_graph`)."""
        from sb3_deco_envs.sumo_graph import env_graph

        return env_graph(self)

    @property
    def simulation_running(self) -> bool:
        """Whether this env's SUMO simulation is running (sumo-rl holds a connection)."""
        return getattr(getattr(self, "sumo_env", None), "sumo", None) is not None

    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        """
        :param seed: SUMO's ``--seed`` for this episode, and the seed of the stream that later unseeded resets
            draw theirs from; never seeded, the ``sumo_seed`` argument applies (sumo-rl's default: ``--random``)
        :param options: unused
        :return: observations and (empty) infos of every agent
        """
        global _libsumo_holder
        _check_libsumo_free(self)
        if seed is not None:
            self._rng = np.random.default_rng(seed)
            sumo_seed: int | str = int(seed)
        elif self._rng is not None:
            sumo_seed = int(self._rng.integers(2**31 - 1))
        else:
            sumo_seed = self._default_seed
        self.sumo_env.sumo_seed = sumo_seed
        self._episode += 1
        user = self._user_cmd or ""
        command = ([] if "--no-step-log" in user else ["--no-step-log true"]) + ([user] if user else [])
        self._trip_file = None
        if self.trip_stats:
            if self._trip_dir is None:
                self._trip_dir = tempfile.mkdtemp(prefix="sumo_trips_")
            self._trip_file = os.path.join(self._trip_dir, f"tripinfo_{self._episode}.xml")
            command.append(
                f"--tripinfo-output {self._trip_file} --tripinfo-output.write-unfinished true "
                "--tripinfo-output.write-undeparted true"
            )
        self.sumo_env.additional_sumo_cmd = " ".join(command)
        obs = self.sumo_env.reset()  # closes the previous simulation, if it still runs, and starts a new one
        if USES_LIBSUMO:
            _libsumo_holder = weakref.ref(self)
        self.agents = list(self.possible_agents)
        self._last_obs = {a: obs[a] for a in self.agents}
        return dict(self._last_obs), {a: {} for a in self.agents}

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        """
        :param actions: agent -> next green phase, for every agent (ignored with ``fixed_ts=True``)
        :return: observations, rewards, terminations (always False), truncations (at ``num_seconds``), infos:
            sumo-rl's ``system_*`` metrics and the agent's own ones, plus :data:`TRIP_KEYS` at the last step
        """
        if not self.agents:
            raise RuntimeError("step() called on an ended episode: call reset() first")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"actions are missing for agents {missing}: every traffic light acts at every step")
        obs, rewards, dones, info = self.sumo_env.step({a: int(actions[a]) for a in self.agents})
        # Every signal acts on the same clock (one delta_time), so all report; keep the last value otherwise.
        self._last_obs.update({a: obs[a] for a in self.agents if a in obs})
        system = {k: v for k, v in info.items() if k.startswith("system_")}
        suffixes = ("_stopped", "_accumulated_waiting_time", "_average_speed")
        infos = {a: {**system, **{a + s: info[a + s] for s in suffixes if a + s in info}} for a in self.agents}
        done = bool(dones["__all__"])
        if done:
            # Closing frees libsumo for other envs, and SUMO writes the tripinfo file (unfinished vehicles too).
            self.sumo_env.close()
            if self._trip_file is not None:
                trips = read_tripinfo(self._trip_file)
                os.remove(self._trip_file)
                for agent_info in infos.values():
                    agent_info.update(trips)
        agents = self.agents
        if done:
            self.agents = []
        return (
            {a: self._last_obs[a] for a in agents},
            {a: float(rewards.get(a, 0.0)) for a in agents},
            {a: False for a in agents},
            {a: done for a in agents},
            infos,
        )

    def state(self) -> np.ndarray:
        """:return: the agents' last observations concatenated in ``possible_agents`` order"""
        return np.concatenate([self._last_obs[a] for a in self.possible_agents]).astype(np.float32)

    def close(self) -> None:
        """Stop the simulation and remove the trip statistics' folder (a later reset starts afresh)."""
        if getattr(self, "sumo_env", None) is not None:
            self.sumo_env.close()
        trip_dir = getattr(self, "_trip_dir", None)
        if trip_dir is not None:
            shutil.rmtree(trip_dir, ignore_errors=True)
            self._trip_dir = None

    def __del__(self) -> None:
        self.close()


def resco_env(name: str, **kwargs: Any) -> SumoParallelEnv:
    """
    One of the RESCO networks sumo-rl ships, at sumo-rl's defaults, as ``sumo_rl.environment.resco_envs`` sets it
    up (an hour of simulated traffic), except that ``num_seconds`` (and any other argument) can be overridden.

    :param name: a key of :data:`RESCO_NETWORKS`
    :param kwargs: :class:`SumoParallelEnv`'s arguments
    :return: the env
    """
    if name not in RESCO_NETWORKS:
        raise ValueError(f"unknown RESCO network {name!r}: choose one of {sorted(RESCO_NETWORKS)}")
    spec = RESCO_NETWORKS[name]
    kwargs.setdefault("num_seconds", RESCO_SECONDS)
    kwargs.setdefault("begin_time", spec["begin"])
    root = os.path.join(NETS, "RESCO")
    return SumoParallelEnv(os.path.join(root, spec["net"]), os.path.join(root, spec["route"]), **kwargs)


def resco_factory(name: str, **kwargs: Any) -> Callable[[], SumoParallelEnv]:
    """:return: a zero-argument (picklable) factory of :func:`resco_env` ``(name, **kwargs)``, for DecoTeam"""
    if name not in RESCO_NETWORKS:
        raise ValueError(f"unknown RESCO network {name!r}: choose one of {sorted(RESCO_NETWORKS)}")
    return functools.partial(resco_env, name, **kwargs)


def grid4x4(**kwargs: Any) -> SumoParallelEnv:
    """RESCO's 4×4 grid: 16 signals, 8 green phases each, 1,473 vehicles in an hour."""
    return resco_env("grid4x4", **kwargs)


def arterial4x4(**kwargs: Any) -> SumoParallelEnv:
    """RESCO's 4×4 avenues: 16 signals, 2,484 vehicles in an hour."""
    return resco_env("arterial4x4", **kwargs)


def copies_kwargs(n_envs: int) -> dict[str, int]:
    """
    :param n_envs: env copies the team should step
    :return: DecoTeam's ``n_envs`` and ``env_workers``: with libsumo, one worker process per copy when there are
        several (one simulation per process); with TraCI, all copies in this process
    """
    return {"n_envs": int(n_envs), "env_workers": int(n_envs) if USES_LIBSUMO and n_envs > 1 else 0}
