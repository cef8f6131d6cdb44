"""Checks that a model file is a whole SB3 zip, read by the class that saved it, before SB3 rebuilds anything.

A truncated zip may still open (the zip of the policy's tensors stored inside it has a directory of its own) but
lacks the ``data`` entry, which SB3 reports as ``AssertionError: No data found``: :func:`zip_problem` says why a
file is not a complete model zip, and :func:`check_model_file` refuses it on one line naming the file.

A team folder's zips must all be at ``team.json``'s step count (:func:`check_step_counts`). A ``safe=True`` load
(:func:`safe_custom_objects`) replaces every pickled entry of a zip by what a fresh model rebuilds, and refuses the
others by name.

SB3's ``load`` builds a model of the class it is called on and then copies the file's state dicts into it: a file
saved by another algorithm (``VDeco.load`` of a Q-Deco agent) fails deep inside ``load_state_dict`` with a list of
missing keys. :func:`check_saved_class` names both classes instead. The saving class is read from the zip's
``data`` entry (``algorithm_class_path``, plain text, recorded by every Deco model) or, for files saved before
that was recorded, from the ``team.json`` of the team folder holding the zip.
"""

from __future__ import annotations

import io
import json
import os
import pathlib
import zipfile
from typing import Any

import numpy as np

from sb3_deco.common import MOVED_MODULES
from sb3_deco.common.agent.buffers import DecoRolloutBuffer
from sb3_deco.common.agent.policies import DecoPolicy
from sb3_deco.common.vec_env.agent_view import AgentVecEnv

#: The ``data`` entry of a Deco model's zip that names the class which saved it (``"module:QualName"``).
CLASS_KEY = "algorithm_class_path"


def class_path(cls: type) -> str:
    """:return: ``"module:QualName"`` of ``cls``, as recorded in model files and ``team.json``"""
    return f"{cls.__module__}:{cls.__qualname__}"


def _zip_file(path: str | pathlib.Path) -> str | None:
    # SB3 adds ".zip" to a path that does not exist as given.
    for candidate in (str(path), f"{path}.zip"):
        if os.path.isfile(candidate):
            return candidate
    return None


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


def read_data(source: Any) -> dict[str, Any] | None:
    """:return: the JSON ``data`` entry of model zip ``source`` (a path or file object), or None if unreadable"""
    try:
        with zipfile.ZipFile(source) as archive:
            data = json.loads(archive.read("data"))
    except (zipfile.BadZipFile, KeyError, OSError, ValueError):
        return None  # not readable here: SB3's own load reports it
    return data if isinstance(data, dict) else None


def saved_class_path(path: str | pathlib.Path | io.BufferedIOBase) -> str | None:
    """
    :param path: a model zip (a path, with or without ``.zip``, or a seekable file object)
    :return: ``"module:QualName"`` of the class that saved it, or None when the file does not say
    """
    if isinstance(path, io.IOBase):
        if not path.seekable():
            return None
        start = path.tell()
        data = read_data(path)
        path.seek(start)
        return data.get(CLASS_KEY) if data else None
    file = _zip_file(path)
    if file is None:
        return None
    data = read_data(file)
    if data and isinstance(data.get(CLASS_KEY), str):
        return data[CLASS_KEY]
    team_file = os.path.join(os.path.dirname(os.path.abspath(file)), "team.json")
    try:
        with open(team_file) as f:
            name = json.load(f).get("algorithm_class")
    except (OSError, ValueError, AttributeError):
        return None
    return name if isinstance(name, str) else None


def check_saved_class(cls: type, path: str | pathlib.Path | io.BufferedIOBase) -> None:
    """
    Refuse to load into ``cls`` a file saved by another class: sb3_deco's classes load only their own files; a
    class defined elsewhere also loads files of the classes it derives from (it extends them).

    :param cls: the class whose ``load`` was called
    :param path: the model file
    :raises ValueError: naming the class saved in the file and the class asked for
    """
    saved = saved_class_path(path)
    if saved is None or saved == class_path(cls):
        return
    if not cls.__module__.startswith("sb3_deco.") and saved in {class_path(c) for c in cls.__mro__}:
        return
    saved_name = saved.rpartition(":")[2]
    raise ValueError(
        f"{path} holds a {saved_name} model ({saved}), not a {cls.__qualname__} one: load it with "
        f"{saved_name}.load, or load the whole team with DecoTeam.load"
    )


def check_model_file(cls: type, path: str | pathlib.Path | io.BufferedIOBase) -> None:
    """
    Refuse a file that is not a complete model zip (:func:`zip_problem`), or that another class saved
    (:func:`check_saved_class`).

    :param cls: the class whose ``load`` was called
    :param path: the model file
    :raises ValueError: naming the file and what is wrong with it
    """
    file = None if isinstance(path, io.IOBase) else _zip_file(path)
    problem = zip_problem(file) if file is not None else None
    if problem:
        raise ValueError(f"{file} is not a complete SB3 model zip: {problem}; restore the file or save the model again")
    check_saved_class(cls, path)


def check_step_counts(path: str, steps: int | None, agents: list[str]) -> None:
    """
    :param path: a saved team's folder
    :param steps: ``team.json``'s step count (None: the zips must agree among themselves)
    :param agents: the team's agents
    :raises ValueError: naming the agents whose zips hold other step counts (unreadable zips are left to the load)
    """
    found = {}
    for agent in agents:
        data = read_data(os.path.join(path, f"{agent}.zip"))
        if data is not None and isinstance(data.get("num_timesteps"), int):
            found[agent] = data["num_timesteps"]
    if steps is None and found:
        steps = max(set(found.values()), key=list(found.values()).count)
    wrong = {a: n for a, n in found.items() if n != steps}
    if wrong:
        raise ValueError(
            f"{path!r} mixes saves: team.json is at {steps} steps but {wrong} (agent: steps) are not, as a save "
            "written in place and cut short leaves; load an intact copy or re-save the team"
        )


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


def _moved_path(path: str) -> str:
    """:return: ``module:name`` with a module of ``sb3_deco.common``'s former flat layout given its name now"""
    module, _, name = path.partition(":")
    package, _, last = module.rpartition(".")
    if package == "sb3_deco.common" and last in MOVED_MODULES:
        return f"{package}.{MOVED_MODULES[last]}:{name}"
    return path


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
    path = _moved_path(str(data.get("policy_class_path", "")))
    if path in policies:
        rebuilt["policy_class"] = policies[path]
    refused = [k for k in pickled if k not in rebuilt]
    if refused:
        raise UnsafeModelFileError(
            f"{file} holds pickled objects {refused} that a safe load cannot rebuild; load it with safe=False if "
            "you trust the file"
            + (" (it was saved before policy_class_path was recorded: re-save it)" if "policy_class" in refused else "")
        )
    return {k: rebuilt[k] for k in pickled}
