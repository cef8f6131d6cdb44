"""The joint env's copies stepped in worker processes.

:class:`SubprocJointVecEnv` splits the ``n_envs`` ParallelEnv copies into contiguous blocks, one per worker
process, each holding a :class:`~sb3_deco.common.vec_env.joint.JointVecEnv` of its block. A vector step sends every
worker its block's actions, the workers step their copies at the same time, and the main process concatenates
their :class:`~sb3_deco.common.vec_env.joint.JointStep` parts in copy order. Copy ``k`` is reset with ``seed + k`` as
in-process, so a run gives the same trajectories, parameters and results with any number of workers (tested).

It pays where stepping the env dominates and cores are free: a Python env such as mpe2 on a machine with more
cores than the team's learning uses. The copies' factories travel to the workers with cloudpickle (lambdas and
closures work); workers start with ``forkserver`` where available, else ``spawn``, as SB3's ``SubprocVecEnv``,
so a script that uses them needs the ``if __name__ == "__main__":`` guard.
"""

from __future__ import annotations

import multiprocessing as mp
import traceback
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv
from stable_baselines3.common.vec_env.base_vec_env import CloudpickleWrapper

from sb3_deco.common.utils import executed_box_action, flat_dim
from sb3_deco.common.vec_env.joint import JointStep, JointVecEnv

#: The JointVecEnv attributes the main process mirrors (read once from worker 0).
SPACE_ATTRIBUTES = (
    "env_name",
    "agents",
    "raw_observation_spaces",
    "observation_spaces",
    "action_spaces",
    "uses_env_state",
    "raw_state_space",
    "state_space",
)


def _worker(remote: Connection, parent: Connection, fns: CloudpickleWrapper) -> None:
    parent.close()
    try:
        joint = JointVecEnv(fns.var)
        remote.send(("ok", {name: getattr(joint, name) for name in SPACE_ATTRIBUTES}))
        while True:
            command, data = remote.recv()
            try:
                if command == "step":
                    result: Any = joint.step(data)
                elif command == "reset":
                    result = joint.reset()
                elif command == "seed":
                    joint.seed(data)
                    result = None
                elif command == "team_indices":
                    joint.team_indices = list(data)
                    result = None
                elif command == "get_attr":
                    name, indices = data
                    result = joint.get_attr(name, indices)
                elif command == "set_attr":
                    name, value, indices = data
                    joint.set_attr(name, value, indices)
                    result = [None] * len(indices)
                elif command == "env_method":
                    name, args, kwargs, indices = data
                    result = joint.env_method(name, args, kwargs, indices)
                elif command == "close":
                    joint.close()
                    remote.send(("ok", None))
                    return
                else:
                    raise ValueError(f"unknown command {command!r}")
                remote.send(("ok", result))
            except Exception as error:  # the main process re-raises it, naming the worker
                remote.send(("error", (type(error), str(error), traceback.format_exc())))
    except Exception as error:
        remote.send(("error", (type(error), str(error), traceback.format_exc())))
    except KeyboardInterrupt:
        pass
    finally:
        remote.close()


class SubprocJointVecEnv:
    """
    :class:`~sb3_deco.common.vec_env.joint.JointVecEnv`'s interface over copies that live in worker processes.

    :param env_fns: one zero-argument factory per copy
    :param n_workers: worker processes (at most one per copy); the copies are split into contiguous blocks
    :param start_method: ``multiprocessing`` start method (``forkserver`` where available, else ``spawn``)
    """

    # Mirrored from worker 0's JointVecEnv (see SPACE_ATTRIBUTES).
    env_name: str
    agents: list[str]
    raw_observation_spaces: list[spaces.Space]
    observation_spaces: list[spaces.Space]
    action_spaces: list[spaces.Space]
    uses_env_state: bool
    raw_state_space: spaces.Space
    state_space: spaces.Space

    def __init__(self, env_fns: Sequence[Callable[[], ParallelEnv]], n_workers: int, start_method: str | None = None):
        n = len(env_fns)
        if not 1 <= int(n_workers) <= n:
            raise ValueError(f"env_workers must be between 1 and n_envs={n}, got {n_workers}")
        self.num_envs = n
        bounds = np.linspace(0, n, int(n_workers) + 1).round().astype(int)
        self._blocks = [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
        if start_method is None:
            start_method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
        context = mp.get_context(start_method)
        self._remotes: list[Connection] = []
        self._processes: list[Any] = []
        for start, stop in self._blocks:
            remote, work_remote = context.Pipe()
            process = context.Process(  # type: ignore[attr-defined]
                target=_worker, args=(work_remote, remote, CloudpickleWrapper(list(env_fns[start:stop]))), daemon=True
            )
            process.start()
            work_remote.close()
            self._remotes.append(remote)
            self._processes.append(process)
        self.closed = False
        attributes = [self._receive(w) for w in range(len(self._remotes))][0]
        for name, value in attributes.items():
            setattr(self, name, value)
        self._team_indices: list[int] = list(range(len(self.agents)))
        self.obs: dict[str, np.ndarray] | None = None
        self.states: np.ndarray | None = None

    # ------------------------------------------------------------------ messaging
    def _receive(self, worker: int) -> Any:
        try:
            status, payload = self._remotes[worker].recv()
        except EOFError:
            raise RuntimeError(
                f"env worker {worker} exited without answering. Workers re-import the main script: a script that "
                'builds a team with env_workers needs the `if __name__ == "__main__":` guard, as SB3\'s '
                "SubprocVecEnv does"
            ) from None
        if status == "error":
            kind, message, trace = payload
            start, stop = self._blocks[worker]
            raise kind(f"in env worker {worker} (copies {start}..{stop - 1}): {message}\n{trace}")
        return payload

    def _call(self, command: str, data: Sequence[Any]) -> list[Any]:
        for remote, item in zip(self._remotes, data, strict=True):
            remote.send((command, item))
        return [self._receive(w) for w in range(len(self._remotes))]

    # ------------------------------------------------------------------ JointVecEnv's interface
    @property
    def team_indices(self) -> list[int]:
        """The agents (indices) whose mean reward is ``r̄``; set on every worker."""
        return self._team_indices

    @team_indices.setter
    def team_indices(self, value: Sequence[int]) -> None:
        self._team_indices = list(value)
        self._call("team_indices", [self._team_indices] * len(self._remotes))

    @property
    def state_dim(self) -> int:
        return flat_dim(self.state_space)

    def seed(self, seed: int | None) -> None:
        """:param seed: copy ``k`` is reset with ``seed + k`` at the next :meth:`reset`"""
        self._call("seed", [None if seed is None else seed + start for start, _ in self._blocks])

    def reset(self) -> tuple[dict[str, np.ndarray], np.ndarray]:
        parts = self._call("reset", [None] * len(self._remotes))
        self.obs = {a: np.concatenate([obs[a] for obs, _ in parts]) for a in self.agents}
        self.states = np.concatenate([states for _, states in parts])
        return self.obs, self.states

    def step(self, actions: Sequence[np.ndarray]) -> JointStep:
        """:param actions: per agent, ``(n_envs, ...)`` executed actions; see :meth:`JointVecEnv.step`"""
        data = [[np.asarray(a)[start:stop] for a in actions] for start, stop in self._blocks]
        parts: list[JointStep] = self._call("step", data)
        joined = JointStep(
            {a: np.concatenate([p.obs[a] for p in parts]) for a in self.agents},
            np.concatenate([p.states for p in parts]),
            np.concatenate([p.rewards for p in parts]),
            np.concatenate([p.team_rewards for p in parts]),
            np.concatenate([p.scores for p in parts]),
            np.concatenate([p.joint_actions for p in parts]),
            np.concatenate([p.terminated for p in parts]),
            np.concatenate([p.truncated for p in parts]),
            [info for p in parts for info in p.infos],
            {a: np.concatenate([p.terminal_obs[a] for p in parts]) for a in self.agents},
            np.concatenate([p.terminal_states for p in parts]),
        )
        self.obs, self.states = joined.obs, joined.states
        return joined

    def executed_action(self, index: int, action: np.ndarray) -> np.ndarray:
        """:return: agent ``index``'s actions as executed (Box actions clipped to the bounds)"""
        return executed_box_action(self.action_spaces[index], action)

    def _per_worker(self, indices: Sequence[int]) -> list[list[int]]:
        return [[k - start for k in indices if start <= k < stop] for start, stop in self._blocks]

    def get_attr(self, name: str, indices: Sequence[int]) -> list[Any]:
        """:return: attribute ``name`` of the copies ``indices``, in that order"""
        return self._gather("get_attr", lambda local: (name, local), indices)

    def set_attr(self, name: str, value: Any, indices: Sequence[int]) -> None:
        self._gather("set_attr", lambda local: (name, value, local), indices)

    def env_method(self, name: str, args: tuple, kwargs: dict, indices: Sequence[int]) -> list[Any]:
        """:return: what method ``name`` of each copy in ``indices`` returns, in that order"""
        return self._gather("env_method", lambda local: (name, args, kwargs, local), indices)

    def _gather(self, command: str, payload: Callable[[list[int]], Any], indices: Sequence[int]) -> list[Any]:
        results = self._call(command, [payload(local) for local in self._per_worker(indices)])
        by_copy = {}
        for (start, _), local, values in zip(self._blocks, self._per_worker(indices), results, strict=True):
            by_copy.update({start + k: v for k, v in zip(local, values, strict=True)})
        return [by_copy[k] for k in indices]

    def close(self) -> None:
        if self.closed:
            return
        for remote in self._remotes:
            try:
                remote.send(("close", None))
                remote.recv()
            except (BrokenPipeError, EOFError):
                pass
        for process in self._processes:
            process.join(timeout=5)
            if process.is_alive():
                process.terminate()
        self.closed = True

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass
