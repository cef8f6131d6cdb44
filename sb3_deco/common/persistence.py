"""Saving and loading teams, and crash-safe checkpoints.

A saved team is a folder: ``<agent>.zip`` per agent (a plain SB3 model file, which ``QDeco.load`` reads on its own),
``team.json`` (agents, graph, consensus settings and random state, step count, spaces) and, when asked for,
``<agent>.replay.pt`` (the reward replay of the agent's estimator, which the zip leaves out).

A **checkpoint folder** holds versions ``v<num_timesteps>/`` (each a saved team; a re-save at the same step is
``v<num_timesteps>-<k>/``) and a pointer file ``LATEST`` naming the newest complete one. A version is written under a
temporary name and renamed to a name no other version has, and only then is the pointer replaced (``os.replace``,
atomic); older versions are removed last. A process killed at any moment leaves ``LATEST`` naming a complete
version, the old one or the new one. :meth:`DecoTeam.load` accepts either kind of folder.

What loading executes: ``team.json`` is read as JSON data; the algorithm class it names is imported only if it is one
of sb3_deco's own (pass ``algo_class`` for others). The agent zips are SB3 model files, whose ``data`` entry holds
cloudpickled objects (spaces, schedules, policy classes, normalisation statistics) that SB3 unpickles: load only
files you trust, as with any SB3 model. ``safe=True`` unpickles nothing: it rebuilds the spaces from the env, the
policy and buffer classes by name among sb3_deco's, and the schedules and rollout state as a fresh model does
(the tensors are read with ``torch.load(weights_only=True)``, as always), and refuses a zip that holds any other
pickled object (a callable learning rate, ``StepDecay``, ``normalize`` statistics, classes in ``policy_kwargs``),
naming it.
"""

from __future__ import annotations

import importlib
import json
import os
import pickle
import re
import shutil
import tempfile
import zipfile
from dataclasses import dataclass
from typing import Any, Protocol

import networkx as nx
import numpy as np
import torch as th

from sb3_deco.common.agent_vec_env import AgentVecEnv
from sb3_deco.common.base_algorithm import DecoOnPolicyAlgorithm
from sb3_deco.common.batched_env import is_batched_env
from sb3_deco.common.buffers import DecoRolloutBuffer
from sb3_deco.common.env_resolution import EnvSpec, env_factory, is_parallel_env
from sb3_deco.common.policies import DecoPolicy
from sb3_deco.version import __version__

TEAM_FILE = "team.json"
TEAM_FORMAT = "sb3_deco.team/1"
LATEST_FILE = "LATEST"
REPLAY_SUFFIX = ".replay.pt"
RNG_SUFFIX = ".rng.pt"


def encode_random_state(state: tuple[th.Tensor, dict[str, Any]]) -> dict[str, Any]:
    """:return: an agent's own (torch, numpy) stream state as tensors and numbers (``weights_only`` loads it)"""
    torch_state, np_state = state
    return {
        "torch": torch_state,
        "numpy_key": th.from_numpy(np.asarray(np_state["state"]["key"], dtype=np.int64)),
        "numpy_pos": int(np_state["state"]["pos"]),
        "numpy_has_gauss": int(np_state["has_gauss"]),
        "numpy_gauss": float(np_state["gauss"]),
    }


def decode_random_state(data: dict[str, Any]) -> tuple[th.Tensor, dict[str, Any]]:
    """The inverse of :func:`encode_random_state`."""
    key = data["numpy_key"].numpy().astype(np.uint32)
    np_state = {
        "bit_generator": "MT19937",
        "state": {"key": key, "pos": int(data["numpy_pos"])},
        "has_gauss": int(data["numpy_has_gauss"]),
        "gauss": float(data["numpy_gauss"]),
    }
    return data["torch"], np_state


def check_save_path(path: str) -> None:
    """:raises ValueError: for a path that names a file or ends in ``.zip`` (a team is a folder, never one zip)"""
    if str(path).lower().endswith(".zip"):
        raise ValueError(
            f"a team is saved as a folder (one SB3 zip per agent plus {TEAM_FILE}), not as one zip: got {path!r}; "
            f"pass a folder name such as {str(path)[:-4]!r}"
        )
    if os.path.isfile(path):
        raise ValueError(f"{path!r} is a file; a team is saved as a folder: pass a new or existing folder name")


def team_folder(path: str) -> str:
    """
    :param path: a saved team's folder, or a checkpoint folder
    :return: the folder holding ``team.json``: ``path`` itself, or the version ``LATEST`` names
    :raises FileNotFoundError: if ``path`` is neither
    """
    if os.path.exists(os.path.join(path, TEAM_FILE)):
        return path
    pointer = os.path.join(path, LATEST_FILE)
    if os.path.exists(pointer):
        with open(pointer) as f:
            version = f.read().strip()
        folder = os.path.join(path, version)
        if os.path.exists(os.path.join(folder, TEAM_FILE)):
            return folder
        raise FileNotFoundError(f"{pointer} names {version!r}, which holds no {TEAM_FILE}")
    raise FileNotFoundError(f"no {TEAM_FILE} in {path!r}: not a saved DecoTeam or a team checkpoint folder")


class SavableTeam(Protocol):
    """What :func:`save_checkpoint` needs of a team: its step count and a way to save itself into a folder."""

    @property
    def num_timesteps(self) -> int: ...  # pragma: no cover

    def save(self, path: str, include_replay: bool = False) -> None: ...  # pragma: no cover


def save_agents(models: dict[str, DecoOnPolicyAlgorithm], path: str, include_replay: bool = False) -> None:
    """Write the files of ``models`` (agent -> learner): zips, replays, random streams, into folder ``path``."""
    check_save_path(path)
    os.makedirs(path, exist_ok=True)
    for agent, model in models.items():
        model.save(os.path.join(path, f"{agent}.zip"))
        replay = getattr(model, "_reward_replay", None)
        if include_replay and replay is not None:
            th.save(replay, os.path.join(path, agent + REPLAY_SUFFIX))
        if model.random_state is not None:
            # The agent's own streams go on where they stopped (rng_streams="agent").
            th.save(encode_random_state(model.random_state), os.path.join(path, agent + RNG_SUFFIX))


def team_file_header(algo_class: type) -> dict[str, Any]:
    """:return: the first keys of ``team.json``: its format, the library's version and the algorithm class"""
    return {
        "format": TEAM_FORMAT,
        "sb3_deco_version": __version__,
        "algorithm": algo_class.__name__,
        "algorithm_class": f"{algo_class.__module__}:{algo_class.__qualname__}",
    }


def write_team_file(path: str, meta: dict[str, Any]) -> None:
    """Write ``meta`` as ``team.json`` into folder ``path``."""
    with open(os.path.join(path, TEAM_FILE), "w") as f:
        json.dump(meta, f, indent=2)


def _fsync_tree(folder: str) -> None:
    for name in os.listdir(folder):
        with open(os.path.join(folder, name), "rb") as f:
            os.fsync(f.fileno())
    _fsync_dir(folder)


def _fsync_dir(folder: str) -> None:
    # A rename is durable once its folder is synced (POSIX; Windows cannot open folders).
    if os.name != "posix":
        return
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


_VERSION = re.compile(r"v(\d{12})(?:-(\d+))?")


def version_steps(name: str) -> int | None:
    """:return: the step count of checkpoint version folder ``name`` (``v<steps>`` or ``v<steps>-<k>``), or None"""
    match = _VERSION.fullmatch(name)
    return int(match.group(1)) if match else None


def _new_version_name(root: str, steps: int) -> str:
    # A re-save at the same step gets a fresh name: the version LATEST names is never touched before LATEST moves.
    base = name = f"v{steps:012d}"
    k = 0
    while os.path.lexists(os.path.join(root, name)):
        k += 1
        name = f"{base}-{k}"
    return name


def _remove_version(root: str, name: str) -> None:
    # Renamed first (atomic), so that a crash half-way through leaves a dot-folder that the next save clears,
    # never a half-deleted folder with a version's name.
    trash = os.path.join(root, f".tmp-old-{name}")
    shutil.rmtree(trash, ignore_errors=True)
    try:
        os.rename(os.path.join(root, name), trash)
    except OSError:
        return
    shutil.rmtree(trash, ignore_errors=True)


def save_checkpoint(
    team: SavableTeam,
    root: str,
    include_replay: bool = True,
    keep: int | None = 2,
    extra_json: dict[str, dict[str, Any]] | None = None,
) -> str:
    """
    Add a version of ``team`` to checkpoint folder ``root`` and point ``LATEST`` at it (atomic; module doc).

    The version is written and synced under a temporary name, renamed to a name that no other version has (a
    re-save at the same step gets ``v<steps>-<k>``), and only then is ``LATEST`` replaced; older versions go last.
    A crash at any point leaves ``LATEST`` naming a complete version: the previous one or the new one.

    :param team: the team
    :param root: the checkpoint folder (created if needed)
    :param include_replay: also save the estimators' reward replays, so that training resumes exactly
    :param keep: how many versions to keep (the oldest are removed after the pointer moved; an older version at the
        same step is always removed); None keeps all
    :param extra_json: files to write into the version as JSON, ``name -> data`` (part of the atomic save)
    :return: the new version's folder
    """
    check_save_path(root)
    os.makedirs(root, exist_ok=True)
    steps = team.num_timesteps
    tmp = tempfile.mkdtemp(prefix=f".tmp-v{steps:012d}-", dir=root)
    team.save(tmp, include_replay)
    for name, data in (extra_json or {}).items():
        with open(os.path.join(tmp, name), "w") as f:
            json.dump(data, f, indent=2)
    _fsync_tree(tmp)
    version = _new_version_name(root, steps)
    final = os.path.join(root, version)
    os.rename(tmp, final)
    _fsync_dir(root)
    pointer_tmp = os.path.join(root, f".{LATEST_FILE}.{os.getpid()}")
    with open(pointer_tmp, "w") as f:
        f.write(version)
        f.flush()
        os.fsync(f.fileno())
    os.replace(pointer_tmp, os.path.join(root, LATEST_FILE))
    _fsync_dir(root)
    # Leftovers of crashed saves, then older versions of this step and those beyond `keep`; never the new one.
    for name in os.listdir(root):
        if name.startswith((".tmp-", f".{LATEST_FILE}.")):
            path = os.path.join(root, name)
            if os.path.isdir(path):
                shutil.rmtree(path, ignore_errors=True)
            else:
                os.remove(path)
    older = [(s, n) for n in os.listdir(root) if n != version and (s := version_steps(n)) is not None]
    stale = [n for s, n in older if s == steps]
    rest = sorted((s, n) for s, n in older if s != steps)
    if keep is not None:
        stale += [n for _, n in rest[: max(0, len(rest) - (keep - 1))]]
    for name in stale:
        _remove_version(root, name)
    return final


class UnsafeModelFileError(ValueError):
    """A ``safe=True`` load met a pickled object it cannot rebuild without unpickling."""


#: Serialized entries of an SB3 zip that a fresh model rebuilds (``_setup_model``, ``learn``): never unpickled.
REBUILT_ON_LOAD = ("lr_schedule", "critic_lr_schedule", "clip_range_schedule", "ep_info_buffer", "ep_success_buffer")


def _subclasses(base: type) -> dict[str, type]:
    found, stack = {}, [base]
    while stack:
        cls = stack.pop()
        stack.extend(cls.__subclasses__())
        found[f"{cls.__module__}:{cls.__qualname__}"] = cls
    return found


def safe_custom_objects(file: str, view: AgentVecEnv) -> dict[str, Any]:
    """
    :param file: an agent's zip
    :param view: the agent's view of the env (its spaces)
    :return: replacements for every pickled entry of the zip's ``data``, so that SB3 unpickles none
    :raises UnsafeModelFileError: naming the entries that cannot be rebuilt
    """
    with zipfile.ZipFile(file) as archive:
        data = json.loads(archive.read("data"))
    pickled = [k for k, v in data.items() if isinstance(v, dict) and ":serialized:" in v]
    obs_shape = view.observation_space.shape or ()
    rebuilt: dict[str, Any] = {
        "observation_space": view.observation_space,
        "action_space": view.action_space,
        "state_space": view.state_space,
        "joint_action_spaces": list(view.joint_action_spaces),
        "rollout_buffer_class": DecoRolloutBuffer,
        "_last_obs": np.zeros((view.num_envs, *obs_shape), dtype=view.observation_space.dtype),
        "_last_episode_starts": np.ones(view.num_envs, dtype=bool),
        **dict.fromkeys(REBUILT_ON_LOAD),
    }
    policies = _subclasses(DecoPolicy)
    if data.get("policy_class_path") in policies:
        rebuilt["policy_class"] = policies[data["policy_class_path"]]
    refused = [k for k in pickled if k not in rebuilt]
    if refused:
        raise UnsafeModelFileError(
            f"{file} holds pickled objects {refused} that a safe load cannot rebuild; load it with safe=False if "
            "you trust the file"
            + (" (it was saved before policy_class_path was recorded: re-save it)" if "policy_class" in refused else "")
        )
    return {k: rebuilt[k] for k in pickled}


def zip_problem(path: str) -> str | None:
    """:return: why ``path`` is not a readable SB3 model zip, or None"""
    if not zipfile.is_zipfile(path):
        return "not a zip archive"
    try:
        with zipfile.ZipFile(path) as archive:
            if "data" not in archive.namelist():
                return "no 'data' entry (truncated or not an SB3 model)"
            bad = archive.testzip()
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        return f"unreadable zip ({exc})"
    return f"damaged entry {bad!r}" if bad else None


def known_algorithm_class(name: str) -> type[DecoOnPolicyAlgorithm] | None:
    """
    :param name: ``"module:Name"``, as ``team.json`` records it
    :return: that class if it is one of sb3_deco's algorithm classes, else None (only a module of the ``sb3_deco``
        package is imported from a name read in a file)
    """
    module, _, qualname = name.partition(":")
    if not module.startswith("sb3_deco.") or not qualname.isidentifier():
        return None
    try:
        cls = getattr(importlib.import_module(module), qualname, None)
    except ImportError:
        return None
    if isinstance(cls, type) and issubclass(cls, DecoOnPolicyAlgorithm):
        return cls
    return None


def resolve_algorithm_class(name: str, algo_class: type[DecoOnPolicyAlgorithm] | None) -> type[DecoOnPolicyAlgorithm]:
    """
    :param name: ``team.json``'s ``algorithm_class`` (``"module:Name"``)
    :param algo_class: the class the caller passed, if any (it must carry that name)
    :return: the class; nothing outside sb3_deco is imported from a name read in a file
    """
    if algo_class is not None:
        if f"{algo_class.__module__}:{algo_class.__qualname__}" != name:
            raise ValueError(f"the team was saved by {name}, not by the algo_class {algo_class.__qualname__}")
        return algo_class
    known = known_algorithm_class(name)
    if known is None:
        raise ValueError(
            f"{name} is not one of sb3_deco's algorithm classes; pass algo_class=<that class> to load a team of a "
            "class defined elsewhere"
        )
    return known


@dataclass
class SavedTeam:
    """A ``team.json``, read and checked: what :meth:`DecoTeam.load` rebuilds a team from."""

    #: The folder holding ``team.json`` and the agents' files.
    path: str
    meta: dict[str, Any]
    algo_class: type[DecoOnPolicyAlgorithm]
    agents: list[str]
    graph: nx.Graph
    #: The consensus manager's options, its seed apart.
    consensus_kwargs: dict[str, Any]
    consensus_seed: int | None


def read_team_file(path: str, algo_class: type[DecoOnPolicyAlgorithm] | None = None) -> SavedTeam:
    """
    :param path: a saved team's folder, or a checkpoint folder (its latest complete version is read)
    :param algo_class: the algorithm class, for one defined outside sb3_deco
    :return: the saved team's record
    :raises ValueError: on a corrupted ``team.json``
    """
    path = team_folder(path)
    meta_path = os.path.join(path, TEAM_FILE)
    try:
        with open(meta_path) as f:
            meta = json.load(f)
        if meta.get("format") != TEAM_FORMAT:
            raise ValueError(f"unknown format {meta.get('format')!r}")
        algo = resolve_algorithm_class(meta["algorithm_class"], algo_class)
        agents, edges, consensus = meta["agents"], meta["graph_edges"], dict(meta["consensus"])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"corrupted {meta_path}: {exc}") from exc
    graph = nx.Graph()
    graph.add_nodes_from(agents)
    graph.add_edges_from(tuple(e) for e in edges)
    seed = consensus.pop("seed", None)
    return SavedTeam(path, meta, algo, list(agents), graph, consensus, seed)


def saved_n_envs(meta: dict[str, Any], env: EnvSpec, n_envs: int | None) -> int:
    """
    :return: the env copies of a reloaded team: the batched env's, ``n_envs``, or the saved number (1 for an
        env instance that cannot be copied)
    """
    if is_batched_env(env):
        return int(env.num_envs)  # type: ignore[union-attr]
    if n_envs is not None:
        return n_envs
    n = int(meta.get("n_envs", 1))
    if is_parallel_env(env) and env_factory(env, 1)[0] is None:
        n = 1
    return n


def check_fixed_agents(meta: dict[str, Any], fixed_policies: dict[str, Any] | None) -> None:
    """:raises ValueError: unless ``fixed_policies`` names exactly the agents the team was saved with fixed"""
    fixed = sorted(meta.get("fixed_agents", []))
    if sorted(fixed_policies or {}) != fixed:
        raise ValueError(
            f"the team was saved with fixed policies for {fixed}; pass fixed_policies for exactly those agents "
            f"(got {sorted(fixed_policies or {})})"
        )


def _reason(exc: BaseException) -> str:
    """:return: why a model file did not load, on one line"""
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(exc))
    if isinstance(exc, pickle.UnpicklingError):
        # torch's weights-only unpickler met an object that is not a tensor: the file is damaged or tampered with.
        found = re.search(r"Unsupported global: GLOBAL (\S+)", text)
        what = f" ({found.group(1)})" if found else ""
        return f"a tensor entry holds an object that is not plain tensor data{what}, which is never unpickled"
    return " ".join(text.split()) or type(exc).__name__


def load_agent(
    joint_env: Any,
    env_index: int,
    algo: type[DecoOnPolicyAlgorithm],
    path: str,
    agent: str,
    device: th.device | str,
    safe: bool,
    rng_streams: str,
) -> DecoOnPolicyAlgorithm:
    """
    :param joint_env: the team's joint env
    :param env_index: the agent's index among the env's agents
    :param algo: the algorithm class
    :param path: the saved team's folder
    :param agent: the agent's name
    :param device: torch device
    :param safe: unpickle nothing from the zip (module doc)
    :param rng_streams: the team's ``rng_streams`` (``"agent"``: the agent's own streams are restored)
    :return: the agent's learner, checked against the env
    """
    view = AgentVecEnv(joint_env, env_index)
    file = os.path.join(path, f"{agent}.zip")
    if not os.path.exists(file):
        raise FileNotFoundError(f"missing model file {file!r} of the saved team")
    problem = zip_problem(file)
    if problem:
        raise ValueError(f"corrupted model file {file!r}: {problem}; re-save the team or restore the file")
    custom_objects = safe_custom_objects(file, view) if safe else None
    try:
        model = algo.load(file, env=view, device=device, custom_objects=custom_objects)
    except (zipfile.BadZipFile, EOFError, RuntimeError, KeyError, pickle.UnpicklingError, json.JSONDecodeError) as exc:
        raise ValueError(
            f"corrupted model file {file!r}: {_reason(exc)}; re-save the team or restore the file"
        ) from exc
    except (ValueError, AssertionError) as exc:
        raise ValueError(f"{agent}'s saved model does not match the env: {_reason(exc)}") from exc
    if model.state_dim != joint_env.state_dim or [repr(s) for s in model.joint_action_spaces or []] != [
        repr(s) for s in joint_env.action_spaces
    ]:
        raise ValueError(f"{agent}'s saved global state or joint action spaces do not match the env")
    replay_file = os.path.join(path, agent + REPLAY_SUFFIX)
    if os.path.exists(replay_file):
        model._reward_replay = th.load(replay_file, map_location=model.device, weights_only=True)
    if rng_streams == "agent":
        rng_file = os.path.join(path, agent + RNG_SUFFIX)
        if not os.path.exists(rng_file):
            raise FileNotFoundError(f"missing random-stream file {rng_file!r} of a team saved with rng_streams='agent'")
        model.own_random_streams(decode_random_state(th.load(rng_file, weights_only=True)))
    return model
