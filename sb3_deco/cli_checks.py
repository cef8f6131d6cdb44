"""What ``sb3-deco`` checks before it creates a run folder: numbers, hyperparameter names and types, file formats.

Every check raises :class:`CLIError` (or argparse's ``ArgumentTypeError``) with one line that names the argument
and says what to pass; :func:`sb3_deco.cli.main` prints it as ``sb3-deco <command>: error: ...`` and exits with 2.
"""

from __future__ import annotations

import argparse
import inspect
import os
import re
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import yaml

from sb3_deco.common.consensus.config import ConsensusConfig
from sb3_deco.common.estimation.config import FLAT_KEYWORDS
from sb3_deco.common.team.config import TeamConfig


class CLIError(ValueError):
    """A bad command line; the message names the argument and says what is valid."""


# ------------------------------------------------------------------ numbers (argparse types)
def positive_int(text: str) -> int:
    """argparse type: an integer >= 1"""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
    return value


def non_negative_int(text: str) -> int:
    """argparse type: an integer >= 0 (0 turns the feature off)"""
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0 (0: off), got {text!r}")
    return value


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0"""
    try:
        value = float(text)
    except ValueError:
        value = 0.0
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return value


# ------------------------------------------------------------------ key:value lists
def parse_value(text: str) -> Any:
    """
    ``True``/``False``/``None``, numbers (``1e-3`` too), YAML lists ``[64, 64]`` and mappings in braces
    ``{architecture: pooled}`` as such; anything else stays a string (``a: b`` without braces too).
    """
    try:
        value = yaml.safe_load(text) if text.strip() else None
    except yaml.YAMLError:
        return text
    if value == "None":  # Python's spelling; YAML's is null
        return None
    if isinstance(value, str):
        try:
            return float(value)  # YAML 1.1 reads "1e-3" (no dot) as a string
        except ValueError:
            return value
    return text if isinstance(value, dict) and not text.lstrip().startswith("{") else value


def parse_kwargs(items: Sequence[str] | None, argument: str) -> dict[str, Any]:
    """:param items: ``key:value`` strings (RL Zoo's syntax) of ``argument``"""
    out = {}
    for item in items or []:
        key, sep, value = item.partition(":")
        if not sep or not key:
            raise CLIError(f"argument {argument}: expected key:value (e.g. n_steps:64), got {item!r}")
        out[key] = parse_value(value)
    return out


# ------------------------------------------------------------------ hyperparameters
#: Constructor arguments of the algorithms that the team sets per agent, or that have their own option.
ALGO_INTERNAL = {
    "self",
    "env",
    "state_space",
    "joint_action_spaces",
    "agent_index",
    "estimator_neighbours",
    "_init_setup_model",
}
#: The learners' former keywords, still taken (with a DeprecationWarning naming ``estimator:``'s fields).
DEPRECATED_ALGO = tuple(k for k in (*FLAT_KEYWORDS, "estimator_kwargs", "actor_warmup_steps") if k not in ALGO_INTERNAL)
#: DecoTeam's own arguments that a hyperparameter file cannot give (objects, or set by the command line).
TEAM_INTERNAL = {"self", "algo_class", "env", "graph", "monitor_dir", "algo_kwargs", "fixed_policies", "config"}
#: The keys of a file's ``team:`` section that the command line sets, and of ``consensus:`` that are objects.
SECTION_INTERNAL = {"self", "monitor_dir", "communicator"}
#: The sections of a hyperparameter file that hold a team config's options, with its class.
SECTIONS = {"team": TeamConfig, "consensus": ConsensusConfig}
#: Arguments set by an option of ``train``, never by a hyperparameter.
OPTION_KEYS = {"seed": "--seed", "verbose": "--verbose", "tensorboard_log": "--tensorboard"}


#: A constructor argument: its parameter, the globals of the module defining it (to read its annotation), and the
#: name of the class whose constructor takes it.
Argument = tuple[inspect.Parameter, dict[str, Any], str]


def _init_parameters(cls: type) -> dict[str, Argument]:
    """:return: the arguments that the constructors ``cls(...)`` runs accept, by name"""
    found: dict[str, Argument] = {}
    for klass in cls.__mro__:
        if "__init__" not in vars(klass):
            continue
        init = vars(klass)["__init__"]
        params = inspect.signature(init).parameters
        for name, param in params.items():
            if param.kind not in (param.VAR_POSITIONAL, param.VAR_KEYWORD):
                found.setdefault(name, (param, vars(inspect.getmodule(init) or object), cls.__name__))
        if not any(p.kind == p.VAR_KEYWORD for p in params.values()):
            break  # this constructor passes nothing further up
    return found


def user_parameters(algo_class: type, team_class: type) -> dict[str, Argument]:
    """:return: the hyperparameters a user may set for ``algo_class`` in a team of ``team_class``, by name"""
    algo = {k: v for k, v in _init_parameters(algo_class).items() if k not in ALGO_INTERNAL | set(OPTION_KEYS)}
    team = {k: v for k, v in _init_parameters(team_class).items() if k not in TEAM_INTERNAL | set(OPTION_KEYS)}
    old = inspect.Parameter.KEYWORD_ONLY
    deprecated: dict[str, Argument] = {k: (inspect.Parameter(k, old), {}, algo_class.__name__) for k in DEPRECATED_ALGO}
    return {**deprecated, **algo, **team}


def _fits(value: Any, hint: Any) -> bool:
    """Whether ``value`` (read from YAML: numbers, strings, lists, dicts, None) can be an argument of type ``hint``."""
    if hint is Any or hint is inspect.Parameter.empty:
        return True
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return any(_fits(value, h) for h in args)
    if hint is type(None):
        return value is None
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if origin is typing.Literal:
        return value in args
    if origin is type:
        return isinstance(value, type)
    if hint is Callable or origin is Callable:
        return callable(value)
    if origin in (dict, Mapping) or hint in (dict, Mapping):
        return isinstance(value, dict)
    if origin in (list, tuple, Sequence) or hint in (list, tuple, Sequence):
        inner = args[0] if args else Any
        return isinstance(value, (list, tuple)) and all(_fits(v, inner) for v in value)
    if isinstance(hint, type):
        return isinstance(value, hint)
    return True  # a hint this cannot judge: the constructor checks the value


def _hint(param: inspect.Parameter, namespace: dict[str, Any]) -> Any:
    annotation = param.annotation
    if not isinstance(annotation, str):
        return annotation
    try:
        return eval(annotation, dict(namespace))  # the module's own names, as typing.get_type_hints does
    except Exception:  # a name imported for type checking only: leave the value to the constructor
        return Any


def check_hyperparams(algo_class: type, team_class: type, params: dict[str, Any], source: Callable[[str], str]) -> None:
    """
    :param algo_class: the algorithm
    :param team_class: the team class (its constructor takes the team's own keys)
    :param params: the hyperparameters, ``env_kwargs`` included
    :param source: the argument a key came from (for the message)
    :raises CLIError: naming unknown or internal keys (with the valid ones), or a value of the wrong type
    """
    accepted = user_parameters(algo_class, team_class)
    valid = sorted({*accepted, *SECTIONS, "env_kwargs"})
    _check_keys(algo_class.__name__, params, accepted, valid, source)
    if "env_kwargs" in params and not isinstance(params["env_kwargs"], (dict, type(None))):
        raise CLIError(f"argument {source('env_kwargs')}: env_kwargs must map keywords to values")
    for section, config_class in SECTIONS.items():
        options = params.get(section) or {}
        if not isinstance(options, dict):
            raise CLIError(f"argument {source(section)}: {section} must map option names to values")
        fields = {k: v for k, v in _init_parameters(config_class).items() if k not in SECTION_INTERNAL}
        _check_keys(f"{section}: ({config_class.__name__})", options, fields, sorted(fields), source)


def _check_keys(
    owner: str, params: dict[str, Any], accepted: dict[str, Argument], valid: list[str], source: Callable[[str], str]
) -> None:
    """:raises CLIError: naming the first key of ``params`` that is an option, unknown, or of the wrong type"""
    options = sorted(k for k in params if k in OPTION_KEYS)
    if options:
        key = options[0]
        raise CLIError(f"argument {source(key)}: {key} is set with {OPTION_KEYS[key]}, not as a hyperparameter")
    unknown = sorted(set(params) - set(valid))
    if unknown:
        raise CLIError(
            f"argument {source(unknown[0])}: {owner} does not accept the hyperparameter(s) {unknown}; "
            f"valid keys: {valid}"
        )
    for key, value in params.items():
        if key not in accepted:
            continue  # env_kwargs and the sections: checked by the caller
        param, namespace, klass = accepted[key]
        if not _fits(value, _hint(param, namespace)):
            default = "" if param.default is param.empty else f", default {param.default!r}"
            raise CLIError(
                f"argument {source(key)}: {key}={value!r} is not a valid value; {klass} takes {key}: "
                f"{param.annotation}{default}"
            )


# ------------------------------------------------------------------ names and files
#: Factory names that say nothing about the env: the run folder is named after the module alone.
GENERIC_FACTORIES = {"parallel_env", "env", "raw_env", "make_env", "make_parallel_env"}


def env_short_name(spec: str) -> str:
    """:return: a run-folder name for env ``spec`` (``module:factory``): ``mpe2.simple_reference_v3:parallel_env``
    gives ``simple_reference_v3``, ``pkg.envs:make_foo`` gives ``envs_make_foo``"""
    module, _, attr = spec.partition(":")
    tail = module.rsplit(".", 1)[-1]
    name = tail if not attr or attr in GENERIC_FACTORIES else f"{tail}_{attr}"
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name)


def next_run_dir(folder: str, name: str) -> str:
    """:return: ``folder/<name>_<n>`` with ``n`` one more than the largest taken (nothing is created)"""
    if os.path.exists(folder) and not os.path.isdir(folder):
        raise CLIError(f"argument -f/--log-folder: {folder!r} is a file; pass a folder for the run folders")
    names = os.listdir(folder) if os.path.isdir(folder) else []
    taken = [int(m.group(1)) for d in names if (m := re.fullmatch(re.escape(name) + r"_(\d+)", d))]
    return os.path.join(folder, f"{name}_{max(taken, default=0) + 1}")


#: Animated formats that PIL writes frame by frame, by file extension.
ANIMATION_EXTENSIONS = {".gif": "GIF", ".png": "PNG", ".apng": "PNG", ".webp": "WEBP"}


def check_animation_path(path: str) -> None:
    """:raises CLIError: unless ``path`` ends in an animated image format PIL can write (``render --out``)"""
    from PIL import Image

    Image.init()
    supported = [ext for ext, fmt in ANIMATION_EXTENSIONS.items() if fmt in Image.SAVE_ALL]
    ext = os.path.splitext(path)[1].lower()
    if ext not in supported:
        raise CLIError(
            f"argument --out: cannot write an animation to {path!r}; use a file name ending in one of {supported} "
            "(for a video, convert the GIF, e.g. ffmpeg -i episode.gif episode.mp4)"
        )


def check_figure_path(path: str) -> None:
    """:raises CLIError: unless matplotlib can save a figure under ``path``'s extension (``plot --out``)"""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    supported = sorted(FigureCanvasAgg.get_supported_filetypes())
    ext = os.path.splitext(path)[1].lower().lstrip(".")
    if ext not in supported:
        raise CLIError(
            f"argument --out: matplotlib cannot write {path!r}; use a file name ending in one of {supported}"
        )
