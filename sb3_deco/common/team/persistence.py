"""Saving and loading teams, and crash-safe checkpoints.

A saved team is a folder: ``<agent>.zip`` per agent (a plain SB3 model file, which ``QDeco.load`` reads on its own),
``team.json`` (agents, graph, consensus settings and random state, step count, spaces) and, when asked for,
``<agent>.replay.pt`` (the reward replay of the agent's estimator, which the zip leaves out).

**A save is atomic** (:func:`save_team`): the team is written into a new sibling folder, synced, and swapped in
whole (:mod:`~sb3_deco.common.team.atomic_folder`), so a save that is interrupted, killed or meets a full disk leaves
the folder holding the complete previous save or the complete new one, never a mix (a disk-full or other
``OSError`` is raised on one line naming the folder, the previous save unchanged). The folder is replaced as a
whole, so a save refuses, before writing anything, a folder that holds anything but a saved team's files. A load
refuses a folder whose agents' zips disagree with ``team.json`` on the step count (a save written in place by an
older version and cut short).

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
import warnings
import zipfile
from dataclasses import dataclass
from typing import Any, Protocol

import networkx as nx
import numpy as np
import torch as th

from sb3_deco.common.agent.base_algorithm import DecoOnPolicyAlgorithm
from sb3_deco.common.agent.load_checks import UnsafeModelFileError as UnsafeModelFileError
from sb3_deco.common.agent.load_checks import check_step_counts, class_path, safe_custom_objects, zip_problem
from sb3_deco.common.team.atomic_folder import fsync_dir, fsync_tree, interrupted_swap, replace_folder, unfinished_saves
from sb3_deco.common.vec_env.agent_view import AgentVecEnv
from sb3_deco.common.vec_env.batched import is_batched_env
from sb3_deco.common.vec_env.resolution import EnvSpec, env_factory, is_parallel_env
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
    :return: the folder holding ``team.json``: ``path`` itself, the version ``LATEST`` names, or (with a warning)
        the complete new save of a save into ``path`` killed between its two renames
    :raises FileNotFoundError: if ``path`` is none of these
    """
    if os.path.exists(os.path.join(path, TEAM_FILE)):
        return path
    swapped = interrupted_swap(path)
    if swapped is not None and os.path.exists(os.path.join(swapped, TEAM_FILE)):
        warnings.warn(
            f"{path!r} is missing: a save into it was killed between its two renames; loading its complete new save "
            f"{swapped!r} (the next save into {path!r} moves it into place)",
            stacklevel=3,
        )
        return swapped
    pointer = os.path.join(path, LATEST_FILE)
    if os.path.exists(pointer):
        with open(pointer) as f:
            version = f.read().strip()
        folder = os.path.join(path, version)
        if os.path.exists(os.path.join(folder, TEAM_FILE)):
            return folder
        raise FileNotFoundError(f"{pointer} names {version!r}, which holds no {TEAM_FILE}")
    unfinished = [] if os.path.exists(path) else unfinished_saves(path)
    if unfinished:
        raise FileNotFoundError(
            f"no saved team at {path!r}: the first save into it was killed before it was complete (the next save "
            f"removes what it left, {unfinished})"
        )
    raise FileNotFoundError(f"no {TEAM_FILE} in {path!r}: not a saved DecoTeam or a team checkpoint folder")


class SavableTeam(Protocol):
    """What :func:`save_checkpoint` needs of a team: its step count and a way to save itself into a folder."""

    @property
    def num_timesteps(self) -> int: ...  # pragma: no cover

    def save(self, path: str, include_replay: bool = False) -> None: ...  # pragma: no cover


#: The names of a saved team's files (``<agent>.zip``, ``.replay.pt``, ``.rng.pt``, ``team.json`` and the JSON
#: files a checkpoint adds): a save replaces a folder that holds only these.
_TEAM_FILE_NAME = re.compile(r".+\.(zip|pt|json)")


def check_save_target(path: str) -> None:
    """
    :param path: where a team is to be saved
    :raises ValueError: for a ``.zip`` or file path (:func:`check_save_path`), or a non-empty folder that is not a
        saved team or that holds other files too: a save replaces the folder as a whole
    """
    check_save_path(path)
    if not os.path.isdir(path) or not os.listdir(path):
        return
    names = sorted(os.listdir(path))
    if TEAM_FILE not in names:
        kind = "a checkpoint folder" if LATEST_FILE in names else "not empty and not a saved team (no team.json)"
        raise ValueError(
            f"{os.fspath(path)!r} is {kind}; a save replaces its folder as a whole: pass a new or empty folder, "
            "or a saved team's"
        )
    other = [n for n in names if not (_TEAM_FILE_NAME.fullmatch(n) and os.path.isfile(os.path.join(path, n)))]
    if other:
        raise ValueError(
            f"{os.fspath(path)!r} holds {other[:5]} besides a saved team's files; a save replaces the folder as a "
            "whole: move them out or save into another folder"
        )


def _save_tensors(obj: Any, file: str) -> None:
    # Through a Python file, so that a full disk is an OSError (torch's own writer raises a RuntimeError).
    with open(file, "wb") as f:
        th.save(obj, f)


def save_agents(models: dict[str, DecoOnPolicyAlgorithm], path: str, include_replay: bool = False) -> None:
    """Write the files of ``models`` (agent -> learner): zips, replays, random streams, into folder ``path``."""
    check_save_path(path)
    os.makedirs(path, exist_ok=True)
    for agent, model in models.items():
        model.save(os.path.join(path, f"{agent}.zip"))
        replay = None if model.estimator is None else model.estimator.replay
        if include_replay and replay is not None:
            _save_tensors(replay, os.path.join(path, agent + REPLAY_SUFFIX))
        if model.random_state is not None:
            # The agent's own streams go on where they stopped (rng_streams="agent").
            _save_tensors(encode_random_state(model.random_state), os.path.join(path, agent + RNG_SUFFIX))


def save_team(
    models: dict[str, DecoOnPolicyAlgorithm], path: str, include_replay: bool, meta: dict[str, Any] | None
) -> None:
    """
    Save a team into folder ``path`` atomically (module doc): refused before anything is written if ``path`` is
    not a new, empty or saved team's folder (:func:`check_save_target`).

    :param models: agent -> learner
    :param path: the folder
    :param include_replay: also write the agents' reward replays
    :param meta: what ``team.json`` holds (None: no ``team.json``)
    :raises OSError: on one line naming ``path`` if writing failed (a full disk); the previous save is unchanged
    """
    check_save_target(path)

    def write(folder: str) -> None:
        save_agents(models, folder, include_replay)
        if meta is not None:
            write_team_file(folder, meta)

    replace_folder(path, write)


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
    fsync_tree(tmp)
    version = _new_version_name(root, steps)
    final = os.path.join(root, version)
    os.rename(tmp, final)
    fsync_dir(root)
    pointer_tmp = os.path.join(root, f".{LATEST_FILE}.{os.getpid()}")
    with open(pointer_tmp, "w") as f:
        f.write(version)
        f.flush()
        os.fsync(f.fileno())
    os.replace(pointer_tmp, os.path.join(root, LATEST_FILE))
    fsync_dir(root)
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


def resolve_algorithm_class(
    name: str, algo_class: type[DecoOnPolicyAlgorithm] | None, where: str = "the folder"
) -> type[DecoOnPolicyAlgorithm]:
    """
    :param name: ``team.json``'s ``algorithm_class`` (``"module:Name"``)
    :param algo_class: the class the caller passed, if any (it must carry that name)
    :param where: the saved team's folder, for the messages
    :return: the class; nothing outside sb3_deco is imported from a name read in a file
    :raises ValueError: naming both classes, if ``algo_class`` is not the saved one
    """
    if algo_class is not None:
        if class_path(algo_class) != name:
            saved = name.rpartition(":")[2]
            fix = f"leave algo_class out (or pass {saved})" if known_algorithm_class(name) else f"pass {saved}"
            raise ValueError(
                f"{where} holds a {saved} team ({name}), but algo_class={algo_class.__qualname__} was passed: {fix}"
            )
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
    :raises ValueError: on a corrupted ``team.json``, another ``algo_class`` than the saved one, or agents' zips at
        other step counts than ``team.json``
    """
    path = team_folder(path)
    meta_path = os.path.join(path, TEAM_FILE)
    try:
        with open(meta_path) as f:
            meta = json.load(f)
        if meta.get("format") != TEAM_FORMAT:
            raise ValueError(f"unknown format {meta.get('format')!r}")
        saved_class, agents, edges = str(meta["algorithm_class"]), meta["agents"], meta["graph_edges"]
        consensus = dict(meta["consensus"])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"corrupted {meta_path}: {exc}") from exc
    algo = resolve_algorithm_class(saved_class, algo_class, repr(path))
    check_step_counts(path, meta.get("num_timesteps"), agents)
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
    if os.path.exists(replay_file) and model.estimator is not None:
        model.estimator.replay = th.load(replay_file, map_location=model.device, weights_only=True)
    if rng_streams == "agent":
        rng_file = os.path.join(path, agent + RNG_SUFFIX)
        if not os.path.exists(rng_file):
            raise FileNotFoundError(f"missing random-stream file {rng_file!r} of a team saved with rng_streams='agent'")
        model.own_random_streams(decode_random_state(th.load(rng_file, weights_only=True)))
    return model
